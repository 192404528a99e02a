"""Map patches: the net's layers as a raster, per-sample patches, and the CVAE's map encoder."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_cvae import SMALL, _cv, _episode
from test_reason import _case, _normal_objects

from drarl_sumo.cli import main
from drarl_sumo.errors import ConfigError
from drarl_sumo.reasoning.cvae import TrajectoryCVAE, batch_from_samples, fit, load_predictor, sample_paths
from drarl_sumo.reasoning.features import (
    MAP_KEY,
    FeatureConfig,
    TrackView,
    case_features,
    map_patches,
    sample_features,
)
from drarl_sumo.reasoning.reason import ReasonConfig, reason_case
from drarl_sumo.sim.netgeom import MAP_LAYERS, lane_shapes, load_net, net_raster

torch.set_num_threads(1)

MAP = FeatureConfig(map_cells=8)
MAP_SMALL = dataclasses.replace(SMALL, map_hidden=8, epochs=2)
LAYER = {name: k for k, name in enumerate(MAP_LAYERS)}


def _mid(points: np.ndarray) -> tuple[float, float]:
    """The point half-way along a polyline."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    half = s[-1] / 2
    k = int(np.searchsorted(s, half)) - 1
    f = (half - s[k]) / seg[k]
    p = points[k] + f * (points[k + 1] - points[k])
    return float(p[0]), float(p[1])


# ----------------------------------------------------------------------------------- raster


def test_the_raster_marks_roads_sidewalks_junctions_and_nothing_off_the_net() -> None:
    raster = net_raster("intersection", box_m=0.5)  # no averaging: a sample is one 0.5 m cell
    roads = [s for s in lane_shapes("intersection") if s.role == "road" and len(s.points) >= 2]
    walks = [s for s in lane_shapes("intersection") if s.role == "sidewalk"]
    for shape in (roads[0], roads[-1]):
        assert raster.sample(*_mid(shape.points))[LAYER["drivable"]] == 1.0
    side = raster.sample(*_mid(walks[0].points))
    assert side[LAYER["walkable"]] == 1.0
    assert side[LAYER["drivable"]] == 0.0
    node = next(n for n in load_net("intersection").getNodes() if len(n.getShape()) >= 3)
    centre = np.asarray(node.getShape()).mean(axis=0)
    assert raster.sample(*centre)[LAYER["junction"]] == 1.0
    np.testing.assert_array_equal(raster.sample(1e5, -1e5), np.zeros(len(MAP_LAYERS)))
    # a (2, 3) grid of points gives (2, 3, C)
    assert raster.sample(np.zeros((2, 3)), np.zeros((2, 3))).shape == (2, 3, len(MAP_LAYERS))


def test_box_averaging_gives_the_covered_share_at_a_road_edge() -> None:
    sharp, soft = net_raster("intersection", box_m=0.5), net_raster("intersection", box_m=4.0)
    road = next(s for s in lane_shapes("intersection") if s.role == "road" and len(s.points) >= 2)
    x, y = _mid(road.points)
    assert soft.sample(x, y)[LAYER["drivable"]] == pytest.approx(1.0, abs=1e-6)  # lanes both sides
    # walk sideways out of the road: the soft layer falls through values strictly between 0 and 1
    d = road.points[-1] - road.points[0]
    normal = np.array([-d[1], d[0]]) / np.hypot(*d)
    offsets = np.arange(0.0, 40.0, 0.25)
    hard = np.array([sharp.sample(*(np.array([x, y]) + o * normal))[0] for o in offsets])
    smooth = np.array([soft.sample(*(np.array([x, y]) + o * normal))[0] for o in offsets])
    assert set(np.unique(hard)) <= {0.0, 1.0}
    assert ((smooth > 0.05) & (smooth < 0.95)).any()
    assert hard[-1] == 0.0


# ---------------------------------------------------------------------------------- patches


def _vehicle_episode(heading: float = 0.0):
    road = next(
        s
        for s in lane_shapes("intersection")
        if s.role == "road" and len(s.points) >= 2 and abs(s.points[-1][1] - s.points[0][1]) < 1e-6
    )  # an east-west lane
    x, y = _mid(road.points)
    return _episode([("car", "vehicle", _cv(81, x, y, 0.0, heading))], 81), (x, y)


def test_patches_are_centred_on_the_object_in_its_local_frame() -> None:
    ep, (x, y) = _vehicle_episode()
    f = sample_features(ep, MAP)
    G = MAP.map_cells
    assert f[MAP_KEY].shape == (f["object"].size, len(MAP_LAYERS), G, G)
    assert f[MAP_KEY].dtype == np.uint8
    raster = net_raster("intersection", MAP.map_cell_m)
    off = (np.arange(G) - (G - 1) / 2) * MAP.map_cell_m
    j, i = 1, 6
    want = raster.sample(x + off[i], y + off[j])
    np.testing.assert_allclose(f[MAP_KEY][0, :, j, i] / 255.0, want, atol=1 / 255)
    # an east-west road: the cells beside the car along x are road, those far north or south less so
    drive = f[MAP_KEY][0, LAYER["drivable"]] / 255.0
    assert drive[G // 2, :].min() > 0.9
    assert drive[[0, -1], G // 2].max() < drive[G // 2, G // 2]


def test_heading_aligned_patches_rotate_with_the_object() -> None:
    ep, (x, y) = _vehicle_episode(heading=math.pi / 2)
    view = TrackView.from_episode(ep)
    G = 8
    cfg = FeatureConfig(map_cells=G)
    x0, y0 = np.array([x + 3.0]), np.array([y - 5.0])
    world = map_patches(view, x0, y0, np.zeros(1), cfg)[0]
    turned = map_patches(view, x0, y0, np.array([math.pi / 2]), cfg)[0]
    # local (x_i, y_j) turned by +90 deg lands on world (-y_j, x_i): cell [i, G-1-j] of the world patch
    for j in range(G):
        for i in range(G):
            np.testing.assert_array_equal(turned[:, j, i], world[:, i, G - 1 - j])


def test_map_patches_need_a_net() -> None:
    ep, _ = _vehicle_episode()
    view = dataclasses.replace(TrackView.from_episode(ep), net=None)
    with pytest.raises(ConfigError, match="name no SUMO network"):
        sample_features(view, MAP)
    assert MAP_KEY not in sample_features(view)  # without a map nothing is asked of the net
    with pytest.raises(ConfigError, match="map_cells"):
        FeatureConfig(map_cells=-1)


def test_a_case_gets_the_patches_of_its_net() -> None:
    case = _case(_normal_objects(), "case-map")
    f = case_features(case, MAP)
    assert f[MAP_KEY].shape[0] == f["object"].size
    assert f[MAP_KEY].any()


# ------------------------------------------------------------------------------------ model


def _map_samples(seed: int, episodes: int) -> dict[str, np.ndarray]:
    from test_reason import _episodes

    parts = []
    for ep in _episodes(seed, episodes):
        f = sample_features(ep, MAP)
        f["episode"] = np.full(f["object"].size, ep.episode)
        f["worker"] = np.zeros(f["object"].size, np.int64)
        parts.append(f)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_the_map_encoder_reads_the_patch() -> None:
    samples = _map_samples(0, 2)
    model = TrajectoryCVAE(MAP_SMALL, MAP).eval()
    batch = batch_from_samples(samples)
    assert batch[MAP_KEY].dtype == torch.float32
    assert float(batch[MAP_KEY].max()) <= 1.0
    with torch.no_grad():
        logits = model.p_z_x(model.encode(batch))
        blank = model.p_z_x(model.encode(batch | {MAP_KEY: torch.zeros_like(batch[MAP_KEY])}))
    assert not torch.allclose(logits, blank)  # the prior over z depends on the map
    without = {k: v for k, v in batch.items() if k != MAP_KEY}
    with pytest.raises(ConfigError, match="map patches"):
        model.encode(without)
    with pytest.raises(ConfigError, match="expected shape"):
        model.encode(batch | {MAP_KEY: batch[MAP_KEY][:, :, :4, :4]})
    with pytest.raises(ConfigError, match="map_cells"):
        TrajectoryCVAE(MAP_SMALL, FeatureConfig())
    with pytest.raises(ConfigError, match="map_hidden"):
        dataclasses.replace(SMALL, map_hidden=-1)


def test_a_map_predictor_trains_saves_and_reasons(tmp_path) -> None:
    metrics = fit(_map_samples(0, 6), _map_samples(1, 2), MAP_SMALL, tmp_path, features=MAP, progress=False)
    assert math.isfinite(metrics["nll_gamma"])
    model = load_predictor(tmp_path / "predictor.pt")
    assert model.features.map_cells == MAP.map_cells
    assert model.map_enc is not None
    samples = _map_samples(2, 1)
    a = sample_paths(model, samples, 50, 3)
    b = sample_paths(model, samples, 50, 3)
    torch.testing.assert_close(a, b)
    case = _case(_normal_objects(), "case-map")
    reason = reason_case(case, model, ReasonConfig(samples=200, n_draws=32, radius_m=None))
    assert reason.pairs_tested > 0
    assert np.all((reason.scores.e >= 0) & (reason.scores.e <= 1))
    assert set(reason.scores.object_row.tolist()) == {0, 1, 2}  # every object of the case is scored


def test_predictor_fit_map_flag(tmp_path, capsys) -> None:
    from test_reason import _episodes

    from drarl_sumo.history import HistoryWriter

    with HistoryWriter(tmp_path / "history") as w:
        for ep in _episodes(3, 6):
            w.add(ep)
    out = tmp_path / "pred"
    toml = tmp_path / "small.toml"
    fields = {**dataclasses.asdict(MAP_SMALL), "epochs": 1, "map_hidden": 0}
    toml.write_text("".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in fields.items()))
    argv = ["predictor", "fit", "--history", str(tmp_path / "history"), "--out", str(out), "--quiet"]
    assert main([*argv, "--config", str(toml)]) == 0  # the map is on by default
    model = load_predictor(out / "predictor.pt")
    assert model.features.map_cells == 12
    assert model.config.map_hidden == 32
    no_map = [*argv[:-3], "--out", str(tmp_path / "nomap"), "--quiet", "--config", str(toml), "--no-map"]
    assert main(no_map) == 0
    assert load_predictor(tmp_path / "nomap" / "predictor.pt").features.map_cells == 0
    capsys.readouterr()
