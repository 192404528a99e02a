"""The calibrated tail (reasoning/tail.py): conformal p-values of the OOD score per kind and step."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drarl_sumo.errors import ConfigError
from drarl_sumo.reasoning.tail import TailCalibration, TailGroup, fit_tail, group_key

KINDS = ("vehicle", "pedestrian", "cyclist")
SETTINGS = {"samples": 1000, "n_draws": 128, "min_kernel_std_m": 0.01, "vehicle_min_kernel_std_m": 0.1}


def _scores(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Scores like the KDE test's: mostly near 1, a heavy tail over many decades."""
    return 10.0 ** (-rng.exponential(scale, size=n))


def test_a_fresh_normal_sample_is_flagged_at_the_rate_e_o() -> None:
    rng = np.random.default_rng(0)
    group = TailGroup.fit(_scores(rng, 50_000, 3.0))
    fresh = group.p_value(_scores(rng, 400_000, 3.0))
    for e_o in (1e-3, 1e-2, 1e-1):
        rate = float((fresh < e_o).mean())
        assert e_o / 1.5 < rate < e_o * 1.5, (e_o, rate)
    # the raw score of the same pairs is far from calibrated (a too sharp tail)
    raw = _scores(rng, 400_000, 3.0)
    assert (raw < 1e-3).mean() > 10 * 1e-3


def test_p_values_are_the_conformal_ranks() -> None:
    values = np.array([1e-30, 1e-12, 1e-6, 1e-3, 0.5, 1.0, 1.0, 1.0])
    group = TailGroup.fit(values, exact=100)
    n = values.size
    assert group.pairs == n
    # a score more extreme than every normal pair: as unusual as n pairs can tell, no less
    assert group.p_value(np.array([0.0, 1e-200]))[0] == pytest.approx(1 / (n + 1))
    assert group.p_value(np.array([1e-200]))[0] == pytest.approx(1 / (n + 1))
    # at the k-th smallest distinct value: (1 + #{e_i <= e}) / (n + 1)
    got = group.p_value(values[:5])
    assert got == pytest.approx((1 + np.arange(1, 6)) / (n + 1))
    assert group.p_value(np.array([1.0]))[0] == pytest.approx(1.0)  # ties count whole
    grid = 10.0 ** np.linspace(-40, 0, 500)
    assert np.all(np.diff(group.p_value(grid)) >= 0)  # monotone: the order of pairs is kept


def test_only_the_tail_is_stored_exactly() -> None:
    rng = np.random.default_rng(1)
    e = _scores(rng, 100_000, 2.0)
    group = TailGroup.fit(e, exact=500, quantiles=100)
    assert len(group.log10_e) < 700
    ordered = np.sort(e)
    assert group.p_value(ordered[:500]) == pytest.approx((2 + np.arange(500)) / (e.size + 1))
    # above the exact tail the interpolated rank is close to the true one
    probe = ordered[[2_000, 20_000, 60_000]]
    true = (1 + np.searchsorted(ordered, probe, side="right")) / (e.size + 1)
    assert group.p_value(probe) == pytest.approx(true, rel=0.05)


def _calibration() -> TailCalibration:
    rng = np.random.default_rng(2)
    e = np.concatenate([_scores(rng, 3000, 1.0), _scores(rng, 3000, 4.0), _scores(rng, 50, 1.0)])
    kinds = np.repeat([0, 1, 2], [3000, 3000, 50])
    steps = np.tile([1, 2], 3025)
    return fit_tail(e, kinds, steps, KINDS, SETTINGS, min_pairs=100, source={"why": "test"})


def test_groups_by_kind_and_step_and_small_groups_keep_the_raw_score() -> None:
    cal = _calibration()
    assert set(cal.groups) == {group_key(k, s) for k in ("vehicle", "pedestrian") for s in (1, 2)}
    e = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-3])
    kinds = np.array([0, 1, 0, 1, 2])
    steps = np.array([2, 2, 1, 1, 2])
    out = cal.apply(e, kinds, steps, KINDS)
    assert out[4] == 1e-3  # cyclists: 25 pairs per step, below min_pairs: raw
    # pedestrians' scores run four times as deep: the same raw e is less unusual for them
    assert out[1] > out[0]
    assert out[0] == pytest.approx(cal.groups["vehicle@2"].p_value(e[:1])[0])
    assert out[2] == pytest.approx(cal.groups["vehicle@1"].p_value(e[:1])[0])


def test_round_trip_and_bad_files(tmp_path) -> None:
    cal = _calibration()
    path = cal.save(tmp_path / "calibration.json")
    again = TailCalibration.load(path)
    e = 10.0 ** np.linspace(-20, 0, 50)
    for key, group in cal.groups.items():
        assert again.groups[key].pairs == group.pairs
        assert again.groups[key].p_value(e) == pytest.approx(group.p_value(e), rel=1e-4)
    assert again.settings == SETTINGS
    assert again.source == {"why": "test"}

    data = json.loads(path.read_text())
    bad = {**data, "format": "other/1"}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match="format"):
        TailCalibration.load(tmp_path / "bad.json")
    key = next(iter(data["groups"]))
    data["groups"][key]["log10_e"] = list(reversed(data["groups"][key]["log10_e"]))
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="not ascending"):
        TailCalibration.load(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match="not JSON"):
        TailCalibration.load(tmp_path / "bad.json")


def test_a_calibration_refuses_other_test_settings() -> None:
    cal = _calibration()
    cal.check_settings(SETTINGS)
    with pytest.raises(ConfigError, match=r"vehicle_min_kernel_std_m = 0.1.*--no-calibration"):
        cal.check_settings({**SETTINGS, "vehicle_min_kernel_std_m": 0.01})
    with pytest.raises(ConfigError, match="samples"):
        cal.check_settings({**SETTINGS, "samples": 300})
    with pytest.raises(ConfigError, match="vehicle_min_kernel_std_m"):
        cal.check_settings({**SETTINGS, "vehicle_min_kernel_std_m": None})


def test_the_shipped_predictor_carries_its_calibration_for_the_default_settings() -> None:
    from drarl_sumo.reasoning.cvae import load_predictor
    from drarl_sumo.reasoning.reason import ReasonConfig
    from drarl_sumo.reasoning.shipped import resolve_predictor

    model = load_predictor(resolve_predictor(None))
    assert model.calibration is not None
    model.calibration.check_settings(ReasonConfig().test_settings())
    for kind in ("vehicle", "pedestrian", "cyclist"):
        for step in (1, 2):
            assert model.calibration.groups[group_key(kind, step)].pairs >= 10_000
    assert ReasonConfig().calibrated is False  # opt-in: README "The operating curve with the calibrated tail"
