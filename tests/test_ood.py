"""The OOD score: the KDE agrees with scipy, the tail probability ``e`` is right where it is
known exactly (a single Gaussian kernel) or by brute force, and the calibration table counts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from drarl_sumo.errors import ConfigError
from drarl_sumo.reasoning.ood import (
    DEFAULT_E_O,
    MIN_KERNEL_VAR_M2,
    flag_rates,
    is_ood,
    kde_logpdf,
    kernel_covariance,
    tail_probability,
)

# Mahalanobis radii where a single Gaussian's tail probability exp(-r^2/2) is 1e-3, 1e-4, 1e-6.
R_1E3, R_1E4, R_1E6 = (math.sqrt(2 * math.log(10**k)) for k in (3, 4, 6))


def _sets(rng: np.random.Generator, b: int, s: int) -> np.ndarray:
    """``b`` random 2-D sample sets: isotropic, stretched and rotated (correlated), far from 0."""
    scales = rng.uniform(0.2, 4.0, size=(b, 1, 2))
    angle = rng.uniform(0, np.pi, size=b)
    rot = np.stack([np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)], axis=-1).reshape(b, 2, 2)
    z = rng.standard_normal((b, s, 2)) * scales
    return np.einsum("bij,bsj->bsi", rot, z) + rng.uniform(-5e3, 5e3, size=(b, 1, 2))


def _blob(s: int = 1000, seed: int = 0) -> np.ndarray:
    """An elongated Gaussian blob of predicted positions: std 2 m along x, 0.7 m along y."""
    return np.random.default_rng(seed).standard_normal((s, 2)) * [2.0, 0.7] + [120.0, -40.0]


def _two_modes(s: int = 1000, seed: int = 1) -> np.ndarray:
    """Turn left or go straight: two thin modes 6 m apart."""
    rng = np.random.default_rng(seed)
    half = s // 2
    straight = rng.standard_normal((half, 2)) * [0.3, 1.0] + [0.0, -3.0]
    left = rng.standard_normal((s - half, 2)) * [1.0, 0.3] + [0.0, 3.0]
    return np.concatenate([straight, left])


def _repeat(x: np.ndarray, n: int) -> np.ndarray:
    return np.broadcast_to(x, (n, *x.shape))


# ----------------------------------------------------------------------------------- the KDE


@pytest.mark.parametrize(("b", "s", "m"), [(1, 3, 1), (3, 40, 5), (2, 1000, 7), (4, 17, 2)])
def test_kde_logpdf_equals_scipy(b: int, s: int, m: int) -> None:
    rng = np.random.default_rng(100 * b + s)
    x = _sets(rng, b, s)
    # Points near the samples and far out in the tails (log densities down to ~-1e4).
    points = x[:, :1] + rng.standard_normal((b, m, 2)) * rng.uniform(0.5, 60.0, size=(b, m, 1))
    ours = kde_logpdf(x, points)
    assert ours.shape == (b, m)
    for i in range(b):
        expected = stats.gaussian_kde(x[i].T).logpdf(points[i].T)
        np.testing.assert_allclose(ours[i], expected, rtol=1e-9, atol=0)


@pytest.mark.parametrize("bw_method", ["silverman", 0.4, 2.5])
def test_kde_logpdf_bandwidth_methods_equal_scipy(bw_method: str | float) -> None:
    rng = np.random.default_rng(7)
    x = _sets(rng, 2, 200)
    points = x[:, :6] + rng.standard_normal((2, 6, 2))
    ours = kde_logpdf(x, points, bw_method=bw_method)
    for i in range(2):
        expected = stats.gaussian_kde(x[i].T, bw_method=bw_method).logpdf(points[i].T)
        np.testing.assert_allclose(ours[i], expected, rtol=1e-9, atol=0)


def test_stationary_object_gets_the_floor_kernel() -> None:
    """All samples equal: the KDE is one isotropic Gaussian of variance MIN_KERNEL_VAR_M2."""
    x = np.full((1, 500, 2), [812.5, -33.25])
    points = np.array([[[812.5, -33.25], [812.51, -33.25], [812.5, -33.21], [900.0, 0.0]]])
    ours = kde_logpdf(x, points)
    assert np.isfinite(ours).all()
    d2 = ((points[0] - x[0, 0]) ** 2).sum(-1)
    expected = -d2 / (2 * MIN_KERNEL_VAR_M2) - math.log(2 * math.pi * MIN_KERNEL_VAR_M2)
    np.testing.assert_allclose(ours[0], expected, rtol=1e-12)
    cov = kernel_covariance(x)
    np.testing.assert_allclose(cov[0], MIN_KERNEL_VAR_M2 * np.eye(2), atol=1e-18)


def test_collinear_samples_have_finite_density_and_only_the_thin_axis_floored() -> None:
    t = np.random.default_rng(3).standard_normal(300)
    x = np.stack([t * 2.0, t * 1.0], axis=-1)[None] + [10.0, 20.0]  # a line at 26.6 degrees
    cov = kernel_covariance(x)
    evals = np.linalg.eigvalsh(cov[0])
    assert evals[0] == pytest.approx(MIN_KERNEL_VAR_M2, rel=1e-9)
    factor = 300 ** (-1 / 6)
    assert evals[1] == pytest.approx(5 * np.var(t, ddof=1) * factor**2, rel=1e-9)  # |(2, 1)|^2 = 5
    values = kde_logpdf(x, np.array([[[10.0, 20.0], [12.0, 21.0], [10.0, 25.0]]]))
    assert np.isfinite(values).all()
    # Off the line the density falls fast, on it slowly.
    assert values[0, 1] > values[0, 2]


def test_normal_sets_are_not_touched_by_the_floor() -> None:
    rng = np.random.default_rng(11)
    x = _sets(rng, 3, 400)
    floored = kernel_covariance(x)
    plain = kernel_covariance(x, min_kernel_var_m2=0.0)
    np.testing.assert_array_equal(floored, plain)
    for i in range(3):
        np.testing.assert_allclose(plain[i], stats.gaussian_kde(x[i].T).covariance, rtol=1e-12)


# ------------------------------------------------------------------------- tail probability


def test_centre_of_a_blob_is_in_distribution() -> None:
    x = _blob()
    e = tail_probability(x[None], x.mean(axis=0, keepdims=True), rng=0)
    assert e.shape == (1,)
    assert e[0] > 0.95
    assert not is_ood(e)[0]


@pytest.mark.parametrize("r", [1.0, 2.0, R_1E3, R_1E4, R_1E6])
def test_single_kernel_matches_the_exact_gaussian_tail(r: float) -> None:
    """A stationary object's samples form one Gaussian kernel: e = exp(-r^2/2) exactly."""
    reps = 16
    sigma = math.sqrt(MIN_KERNEL_VAR_M2)
    centre = np.array([431.0, 77.0])
    direction = np.array([math.cos(1.1), math.sin(1.1)])
    x = _repeat(np.tile(centre, (1000, 1)), reps)
    real = np.tile(centre + r * sigma * direction, (reps, 1))
    e = tail_probability(x, real, rng=5)
    exact = math.exp(-r * r / 2)
    assert e.mean() == pytest.approx(exact, rel=0.1)
    assert np.all((e > 0.6 * exact) & (e < 1.5 * exact))


@pytest.mark.parametrize("r", [1.0, 3.0, R_1E4, R_1E6])
def test_wide_kernel_blob_matches_the_gaussian_tail(r: float) -> None:
    """Kernels much wider than the spread of their centres: the KDE is nearly one Gaussian."""
    reps = 16
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1000, 2)) @ np.array([[0.8, 0.0], [0.5, 0.3]]).T + [50.0, 60.0]
    factor = 6.0
    total_cov = np.cov(x.T) * ((len(x) - 1) / len(x) + factor**2)  # mixture covariance
    offset = np.linalg.cholesky(total_cov) @ np.array([r * math.cos(2.0), r * math.sin(2.0)])
    e = tail_probability(_repeat(x, reps), np.tile(x.mean(0) + offset, (reps, 1)), rng=9, bw_method=factor)
    exact = math.exp(-r * r / 2)
    assert e.mean() == pytest.approx(exact, rel=0.1)
    assert np.all((e > 0.6 * exact) & (e < 1.5 * exact))


def test_e_decreases_as_the_real_point_moves_away() -> None:
    x = _blob()
    steps = np.arange(0.0, 9.0, 1.0)  # metres along the long axis: e from ~1 to ~1e-8
    real = x.mean(axis=0) + np.stack([steps, 0.3 * steps], axis=-1)
    e = tail_probability(_repeat(x, len(steps)), real, rng=3)
    assert e[0] > 0.9
    assert e[-1] < 1e-6
    assert np.all(np.diff(e) < 0)


def test_e_resolves_far_below_one_over_the_draw_count() -> None:
    x = _blob()
    far = x.mean(axis=0) + np.array([[7.2, 0.0], [8.0, 0.0], [9.0, 0.0]])
    e = tail_probability(_repeat(x, 3), far, rng=4, n_draws=64)
    assert np.all(e > 0)
    assert np.all(e < 1e-3)
    assert e[0] > e[1] > e[2]


def _brute_force_e(x: np.ndarray, real: np.ndarray, n: int, seed: int) -> tuple[float, float]:
    """Reference e and its standard error by radially conditioned Monte Carlo (slow, exact).

    In whitened coordinates every kernel is N(0, I) and k(y) >= N_j(y) / S, so k(y) < k(q)
    needs |y - u_j| > rho with rho^2 = 2 log(1 / (2 pi S k(q))): draw a kernel j, a direction
    and a radius conditioned on exceeding rho, and weight the hit rate by exp(-rho^2/2).
    """
    rng = np.random.default_rng(seed)
    s = len(x)
    cov = kernel_covariance(x[None])[0]
    chol = np.linalg.cholesky(cov)
    u = np.linalg.solve(chol, (x - x.mean(0)).T).T
    z = np.linalg.solve(chol, real - x.mean(0))

    def log_k(y: np.ndarray) -> np.ndarray:
        out = []
        for c in range(0, len(y), 500):
            d2 = ((y[c : c + 500, None, :] - u[None]) ** 2).sum(-1)
            top = (-0.5 * d2).max(1)
            out.append(np.log(np.exp(-0.5 * d2 - top[:, None]).sum(1)) + top)
        return np.concatenate(out) - math.log(s) - math.log(2 * math.pi)

    level = log_k(z[None])[0]
    rho2 = max(0.0, 2 * (-math.log(2 * math.pi * s) - level))
    j = rng.integers(0, s, n)
    theta = rng.uniform(0, 2 * math.pi, n)
    radius = np.sqrt(rho2 + 2 * rng.exponential(size=n))
    y = u[j] + radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
    hit = log_k(y) < level
    scale = math.exp(-rho2 / 2)
    return scale * hit.mean(), scale * hit.std() / math.sqrt(n)


@pytest.mark.parametrize(
    ("sample_set", "offset"),
    [("two_modes", [0.0, 0.0]), ("two_modes", [2.5, 0.0]), ("blob", [6.6, 0.0])],
    ids=["between-modes", "beside-modes", "blob-edge"],
)
def test_e_agrees_with_brute_force_on_non_gaussian_sets(sample_set: str, offset: list[float]) -> None:
    x = _two_modes() if sample_set == "two_modes" else _blob()
    real = x.mean(axis=0) + np.array(offset)
    reference, stderr = _brute_force_e(x, real, n=40_000, seed=8)
    e = tail_probability(_repeat(x, 8), np.tile(real, (8, 1)), rng=6)
    assert 1e-5 < reference < 0.5
    assert e.mean() == pytest.approx(reference, rel=0.08 + 3 * stderr / reference)


def test_batch_shapes_and_range() -> None:
    rng = np.random.default_rng(21)
    x = _sets(rng, 6, 300)
    real = x[:, 0] + rng.standard_normal((6, 2)) * 3.0
    real[-1] += 1e4  # hopelessly far: 10 km away
    e = tail_probability(x, real, rng=1)
    assert e.shape == (6,)
    assert e.dtype == np.float64
    assert np.all((e >= 0) & (e <= 1))
    assert e[-1] < 1e-30


def test_seeded_and_deterministic() -> None:
    x = _repeat(_two_modes(), 5)
    real = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.5], [3.0, 3.0], [0.5, -3.0]])
    first = tail_probability(x, real, rng=42)
    np.testing.assert_array_equal(first, tail_probability(x, real, rng=42))
    np.testing.assert_array_equal(first, tail_probability(x, real, rng=np.random.default_rng(42)))
    other = tail_probability(x, real, rng=43)
    assert not np.array_equal(first, other)
    np.testing.assert_allclose(other, first, rtol=0.5)


def test_few_samples_and_small_draw_count() -> None:
    x = np.array([[[0.0, 0.0], [1.0, 0.2], [0.3, 1.1]]])
    e = tail_probability(x, np.array([[0.4, 0.4]]), rng=0, n_draws=8)
    assert 0 < e[0] <= 1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"samples": np.zeros((2, 10, 3))}, "samples"),
        ({"samples": np.zeros((2, 1, 2))}, "samples"),
        ({"samples": np.full((2, 10, 2), np.nan)}, "samples"),
        ({"real": np.zeros((3, 2))}, "real"),
        ({"real": np.array([[0.0, np.inf], [0.0, 0.0]])}, "real"),
        ({"bw_method": "gauss"}, "bw_method"),
        ({"bw_method": -1.0}, "bw_method"),
        ({"n_draws": 4}, "n_draws"),
        ({"rng": "seed"}, "rng"),
        ({"min_kernel_var_m2": 0.0}, "min_kernel_var_m2"),
    ],
)
def test_bad_arguments_raise_naming_the_field(kwargs: dict, field: str) -> None:
    args = {"samples": np.random.default_rng(0).standard_normal((2, 10, 2)), "real": np.zeros((2, 2))}
    args.update(kwargs)
    samples, real = args.pop("samples"), args.pop("real")
    with pytest.raises(ConfigError, match=field):
        tail_probability(samples, real, **args)


def test_kde_logpdf_rejects_mismatched_points() -> None:
    with pytest.raises(ConfigError, match="points"):
        kde_logpdf(np.zeros((2, 5, 2)) + np.arange(5)[:, None], np.zeros((3, 1, 2)))


# ----------------------------------------------------------------- threshold and calibration


def test_is_ood_is_strictly_below_the_threshold() -> None:
    e = np.array([0.0, 5e-5, DEFAULT_E_O, 2e-4, 1.0])
    np.testing.assert_array_equal(is_ood(e), [True, True, False, False, False])
    np.testing.assert_array_equal(is_ood(e, e_o=1e-3), [True, True, True, True, False])
    assert DEFAULT_E_O == 1e-4
    for bad in (0.0, -1e-4, 1.5, float("nan"), "1e-4"):
        with pytest.raises(ConfigError, match="e_o"):
            is_ood(e, e_o=bad)


def test_flag_rates_counts_and_is_json_able() -> None:
    e = np.array([[1e-7, 1e-5, 3e-4], [0.02, 0.5, 1.0]])
    table = flag_rates(e, thresholds=[1e-2, 1e-6, 1e-4, 1e-3])
    assert table["n_pairs"] == 6
    assert [row["e_o"] for row in table["table"]] == [1e-6, 1e-4, 1e-3, 1e-2]
    assert [row["n_flagged"] for row in table["table"]] == [1, 2, 3, 3]
    assert [row["rate"] for row in table["table"]] == pytest.approx([1 / 6, 2 / 6, 3 / 6, 3 / 6])
    assert json.loads(json.dumps(table)) == table
    # Consistent with is_ood at every threshold.
    for row in table["table"]:
        assert row["n_flagged"] == int(is_ood(e, row["e_o"]).sum())


def test_e_is_uniform_when_the_real_position_follows_the_kde() -> None:
    """Normal history of a perfect predictor: real ~ K, so P(e < e_o) = e_o at every e_o."""
    rng = np.random.default_rng(17)
    b, s = 400, 300
    x = _sets(rng, b, s)
    chol = np.linalg.cholesky(kernel_covariance(x))
    pick = x[np.arange(b), rng.integers(0, s, b)]
    real = pick + np.einsum("bij,bj->bi", chol, rng.standard_normal((b, 2)))
    table = flag_rates(tail_probability(x, real, rng=2), thresholds=[0.05, 0.25, 0.5, 0.75])
    rates = [row["rate"] for row in table["table"]]
    assert rates == pytest.approx([0.05, 0.25, 0.5, 0.75], abs=0.07)


def test_flag_rates_rejects_non_finite_and_empty_thresholds() -> None:
    with pytest.raises(ConfigError, match="e_values"):
        flag_rates([0.1, float("nan")])
    with pytest.raises(ConfigError, match="thresholds"):
        flag_rates([0.1], thresholds=[])
    with pytest.raises(ConfigError, match="e_o"):
        flag_rates([0.1], thresholds=[2.0])
    assert flag_rates([], thresholds=[0.1]) == {
        "n_pairs": 0,
        "table": [{"e_o": 0.1, "n_flagged": 0, "rate": 0.0}],
    }


def test_a_kernel_floor_per_pair_equals_one_floor_at_a_time() -> None:
    rng = np.random.default_rng(3)
    samples = rng.normal(scale=0.01, size=(3, 200, 2))  # centimetre-tight clouds
    real = np.array([[0.1, 0.0], [0.1, 0.0], [0.1, 0.0]])
    floors = np.array([0.01, 0.1, 0.3]) ** 2
    together = tail_probability(samples, real, rng=5, min_kernel_var_m2=floors)
    for b in range(3):
        alone = tail_probability(samples[b : b + 1], real[b : b + 1], rng=5, min_kernel_var_m2=floors[b])
        assert together[b] == pytest.approx(alone[0], rel=0.3, abs=1e-12)
    assert together[0] < 1e-6 < together[1] < together[2]  # 10 cm off: OOD only at the 1 cm floor
    with pytest.raises(ConfigError, match="min_kernel_var_m2"):
        tail_probability(samples, real, min_kernel_var_m2=np.array([0.01, 0.0, 0.01]))
    with pytest.raises(ConfigError, match="min_kernel_var_m2"):
        tail_probability(samples, real, min_kernel_var_m2=np.array([0.01, 0.01]))
