"""The net geometry's library-backed helpers give the answers of the numpy code they replaced.

``_inside`` is matplotlib's point-in-polygon and ``_box_average`` scipy's uniform filter; the
references below are the hand-written versions they replaced (issue 16), kept here so the
equality stays checked on the shipped nets.
"""

from __future__ import annotations

import numpy as np
import pytest

from drarl_sumo.nets import known_nets
from drarl_sumo.sim import netgeom


def _inside_reference(poly: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over the polygon's edges."""
    xs, ys = poly[:, 0][None, :], poly[:, 1][None, :]
    x2, y2 = np.roll(xs, -1, axis=1), np.roll(ys, -1, axis=1)
    px, py = x[:, None], y[:, None]
    dy = np.where(y2 != ys, y2 - ys, 1e-12)
    crosses = ((ys > py) != (y2 > py)) & (px < (x2 - xs) * (py - ys) / dy + xs)
    return np.count_nonzero(crosses, axis=1) % 2 == 1


def _box_average_reference(layer: np.ndarray, k: int) -> np.ndarray:
    """Mean over a ``k x k`` box by an integral image (zero padding)."""
    if k <= 1:
        return layer
    lo, hi = (k - 1) // 2, k // 2
    padded = np.pad(layer, ((lo + 1, hi), (lo + 1, hi)))
    ii = padded.cumsum(0).cumsum(1)
    H, W = layer.shape
    total = ii[k:, k:] - ii[:-k, k:] - ii[k:, :-k] + ii[:-k, :-k]
    return (total[:H, :W] / (k * k)).astype(np.float32)


def _polygons(name: str) -> list[np.ndarray]:
    graph = netgeom._ped_graph(name)
    polys = [graph.points[lid] for lid in graph.lanes if graph.role[lid] == "walkingarea"]
    polys += [np.asarray(node.getShape(), dtype=np.float64) for node in netgeom.load_net(name).getNodes()]
    return [p for p in polys if len(p) >= 3]


@pytest.mark.parametrize("k", [2, 3, 4, 5])
def test_the_box_average_is_the_integral_image_one(k):
    layer = (np.random.default_rng(k).random((60, 80)) < 0.3).astype(np.float32)
    got = netgeom._box_average(layer, k)
    assert got.dtype == np.float32
    assert got.shape == layer.shape
    np.testing.assert_allclose(got, _box_average_reference(layer, k), rtol=0, atol=1e-6)
    if k % 2 == 0:  # the shipped raster's box (2 m of 0.5 m cells): bit for bit
        assert np.array_equal(got, _box_average_reference(layer, k))
    # the box reaches one cell further towards higher indices for an even k, as before
    one = np.zeros((9, 9), np.float32)
    one[4, 4] = 1.0
    assert np.array_equal(netgeom._box_average(one, k) > 0, _box_average_reference(one, k) > 0)


@pytest.mark.parametrize("name", known_nets())
def test_point_in_polygon_agrees_on_every_walking_area_and_junction(name):
    rng = np.random.default_rng(0)
    polys = _polygons(name)
    assert len(polys) >= 4
    for poly in polys:
        lo, hi = poly.min(axis=0) - 2.0, poly.max(axis=0) + 2.0
        pts = lo + rng.random((4000, 2)) * (hi - lo)
        got = netgeom._inside(poly, pts[:, 0], pts[:, 1])
        assert got.dtype == bool
        assert np.array_equal(got, _inside_reference(poly, pts[:, 0], pts[:, 1]))
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    assert netgeom._inside(square, np.array([1.0, 3.0]), np.array([1.0, 1.0])).tolist() == [True, False]


@pytest.mark.parametrize("name", known_nets())
def test_the_net_raster_is_unchanged(name, monkeypatch):
    new = netgeom.net_raster.__wrapped__(name)
    monkeypatch.setattr(netgeom, "_inside", _inside_reference)
    monkeypatch.setattr(netgeom, "_box_average", _box_average_reference)
    old = netgeom.net_raster.__wrapped__(name)
    assert new.layers.shape == old.layers.shape
    assert np.array_equal(new.layers, old.layers)
