"""Trace-back and the ``drarl reason`` / ``drarl eval-reasoning`` commands.

A small CVAE trained on constant-velocity history must call constant-velocity objects normal
and find a pedestrian that suddenly sprints, with its onset.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cvae import SMALL, _cv

from drarl_sumo import nets
from drarl_sumo.cases import Case, EgoTrack, ObjectTracks
from drarl_sumo.cli import main
from drarl_sumo.errors import ConfigError
from drarl_sumo.experiments.reasoning_eval import case_outcome, eval_reasoning, summarise
from drarl_sumo.history import Episode
from drarl_sumo.mcap_io import write_case
from drarl_sumo.reasoning.cvae import fit, load_predictor
from drarl_sumo.reasoning.features import sample_features
from drarl_sumo.reasoning.reason import (
    ObjectReason,
    PairScores,
    ReasonConfig,
    filter_radius,
    reason_case,
    split_reactions,
    trace_back,
)
from drarl_sumo.reasons import read_reasons
from drarl_sumo.scenarios.labels import CaseLabel, ReasonObject, write_labels

torch.set_num_threads(1)

STATE = ("x", "y", "yaw", "vx", "vy")
DT = 0.1
T = 81  # 8 s
ONSET_S = 5.0
FAST = ReasonConfig(samples=300, radius_m=None, n_draws=64)
#: Epochs of the small test predictor. 6 (test_cvae.SMALL's) left it at the edge: on the machine
#: of 2026-12-17 (AMD EPYC, numpy 2.4) a constant-velocity walker came out at e = 1.6e-7 and 6
#: tests failed, on the old code too; 10, 12 and 16 epochs all pass.
EPOCHS = 12


# ---------------------------------------------------------------------------------- helpers


def _sprint(x0: float, y0: float, speed: float, heading: float, onset: float, sprint: float) -> dict:
    """Walks at ``speed``; from ``onset`` on, runs at ``sprint`` m/s at right angles."""
    track = _cv(T, x0, y0, speed, heading)
    t = DT * np.arange(T)
    after = t > onset
    side = heading - math.pi / 2
    dx, dy = sprint * math.cos(side), sprint * math.sin(side)
    track["x"] = track["x"] + np.where(after, dx * (t - onset), 0.0)
    track["y"] = track["y"] + np.where(after, dy * (t - onset), 0.0)
    track["vx"] = np.where(after, track["vx"] + dx, track["vx"])
    track["vy"] = np.where(after, track["vy"] + dy, track["vy"])
    return track


def _ego(x0: float = -30.0, speed: float = 5.0) -> EgoTrack:
    t = DT * np.arange(T)
    return EgoTrack(
        x=x0 + speed * t,
        y=np.full(T, -1.6),
        yaw=np.zeros(T),
        vx=np.full(T, speed),
        vy=np.zeros(T),
        length_m=4.5,
        width_m=1.8,
    )


def _tracks(objects: list[tuple[str, str, dict]]) -> ObjectTracks:
    N = len(objects)
    return ObjectTracks(
        ids=tuple(o[0] for o in objects),
        kinds=tuple(o[1] for o in objects),
        **{n: np.stack([o[2][n] for o in objects]) for n in STATE},
        length_m=np.array([4.5 if o[1] == "vehicle" else 0.5 for o in objects]),
        width_m=np.array([1.8 if o[1] == "vehicle" else 0.5 for o in objects]),
        valid=np.ones((N, T), bool),
    )


def _episodes(seed: int, episodes: int) -> list[Episode]:
    """Normal history: constant-velocity objects around an ego driving along +x."""
    rng = np.random.default_rng(seed)
    speeds = {"vehicle": (4.0, 10.0), "pedestrian": (0.8, 1.6)}
    out = []
    for e in range(episodes):
        objects = []
        for i, kind in enumerate(("vehicle", "vehicle", "pedestrian", "pedestrian", "pedestrian")):
            xy = rng.uniform(-25, 25, 2)
            track = _cv(T, *xy, rng.uniform(*speeds[kind]), rng.uniform(-math.pi, math.pi))
            objects.append((f"o{i}", kind, track))
        ep = Episode(
            episode=e,
            net="intersection",
            seed=1,
            worker=0,
            dt=DT,
            t0=0.0,
            ego=_ego(rng.uniform(-40.0, -20.0), rng.uniform(3.0, 7.0)),
            objects=_tracks(objects),
            outcome="passed",
        )
        out.append(ep)
    return out


def _history(seed: int, episodes: int) -> dict[str, np.ndarray]:
    parts = []
    for ep in _episodes(seed, episodes):
        f = sample_features(ep)
        f["episode"] = np.full(f["object"].size, ep.episode)
        f["worker"] = np.zeros(f["object"].size, np.int64)
        parts.append(f)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _case(objects: list[tuple[str, str, dict]], case_id: str) -> Case:
    """A case on the intersection net with the ego driving by the objects."""
    t = DT * np.arange(T)
    return Case(
        case_id=case_id,
        vehicle_id="av-1",
        net="intersection",
        net_sha256=nets.get_net("intersection").sha256,
        dt=DT,
        t=t,
        ego_route=("W2C", "C2E"),
        disengagement_time=float(t[-1]),
        source="synthetic",
        created_at="2025-03-01T12:00:00+00:00",
        ego=_ego(),
        objects=_tracks(objects),
    ).validate()


def _normal_objects() -> list[tuple[str, str, dict]]:
    return [
        ("car_a", "vehicle", _cv(T, -40.0, 1.6, 8.0, 0.0)),
        ("car_b", "vehicle", _cv(T, 20.0, -10.0, 6.0, math.pi / 2)),
        ("walker", "pedestrian", _cv(T, 5.0, 8.0, 1.2, math.pi)),
    ]


@pytest.fixture(scope="module")
def predictor(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("predictor")
    fit(_history(0, 16), _history(1, 3), dataclasses.replace(SMALL, epochs=EPOCHS), out, progress=False)
    return out / "predictor.pt"


@pytest.fixture(scope="module")
def rush_case() -> Case:
    objects = [*_normal_objects(), ("rusher", "pedestrian", _sprint(-5.0, 6.0, 1.0, 0.0, ONSET_S, 4.0))]
    return _case(objects, "case-rush")


# ------------------------------------------------------------------------------ trace-back


def _scores(rows, times, e, dist=None) -> PairScores:
    P = len(rows)
    return PairScores(
        object_row=np.asarray(rows),
        time=np.asarray(times, float),
        e=np.asarray(e, float),
        distance_m=np.asarray(dist if dist is not None else [5.0] * P, float),
        real=np.zeros((P, 2)),
        origin=np.zeros((P, 2)),
    )


def test_trace_back_takes_each_objects_first_ood_frame_up_to_d(rush_case) -> None:
    d = rush_case.disengagement_time
    # object 0: OOD at 3.0 and 4.0 (b = 3.0); object 1 never; object 3 only after d (ignored).
    s = _scores(
        [0, 0, 0, 1, 1, 3, 3],
        [2.0, 3.0, 4.0, 3.0, 4.0, d - 1.0, d + 0.5],
        [0.5, 1e-6, 1e-9, 0.3, 2e-4, 0.2, 1e-12],
    )
    flagged = trace_back(rush_case, s, 1e-4)
    assert [o.id for o in flagged] == [rush_case.objects.ids[0]]
    only = flagged[0]
    assert only.b_time == 3.0
    assert only.d_time == d
    assert only.min_e == pytest.approx(1e-9)
    assert only.ood_times == (3.0, 4.0)
    # the threshold is strict: e == e_o is not OOD
    assert trace_back(rush_case, _scores([1], [3.0], [1e-4]), 1e-4) == ()


def test_persistence_drops_a_transient_and_keeps_a_run_or_the_last_frame(rush_case) -> None:
    d = rush_case.disengagement_time
    # object 0: one OOD frame at 3.0, then back in distribution; object 1: OOD at 4.0 and 4.5;
    # object 2: OOD only at its last tested frame (the log ends before it could persist)
    s = _scores(
        [0, 0, 0, 1, 1, 1, 1, 2, 2],
        [2.5, 3.0, 3.5, 3.5, 4.0, 4.5, 5.0, d - 1.5, d - 1.0],
        [0.5, 1e-9, 0.4, 0.3, 1e-6, 1e-7, 0.3, 0.2, 1e-8],
    )
    ids = rush_case.objects.ids
    paper = {o.id: o.b_time for o in trace_back(rush_case, s, 1e-4, persistence=1)}
    assert paper == {ids[0]: 3.0, ids[1]: 4.0, ids[2]: d - 1.0}
    two = {o.id: o.b_time for o in trace_back(rush_case, s, 1e-4, persistence=2)}
    assert two == {ids[1]: 4.0, ids[2]: d - 1.0}
    assert {o.id for o in trace_back(rush_case, s, 1e-4, persistence=3)} == {ids[2]}


def test_radius_filter_keeps_only_pairs_near_the_ego(rush_case) -> None:
    s = _scores([0, 0, 1], [2.0, 3.0, 3.0], [1e-9, 1e-9, 1e-9], dist=[30.0, 15.0, 25.0])
    near = filter_radius(s, 20.0)
    assert near.object_row.tolist() == [0]
    assert near.time.tolist() == [3.0]
    assert [o.b_time for o in trace_back(rush_case, near, 1e-4)] == [3.0]
    assert filter_radius(s, None) is s


def test_reason_config_rejects_bad_values() -> None:
    bad_values = (
        {"samples": 1},
        {"e_o": 0.0},
        {"e_o": 1.5},
        {"radius_m": -1.0},
        {"n_draws": 2},
        {"seed": -1},
    )
    kernels = (
        {"min_kernel_std_m": 0.0},
        {"vehicle_min_kernel_std_m": -0.1},
        {"vehicle_min_kernel_std_m": True},
    )
    for bad in (*bad_values, {"persistence": 0}, *kernels):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ReasonConfig(**bad)


# ------------------------------------------------------------------------ with a predictor


def test_a_sprinting_pedestrian_is_found_with_its_onset(predictor, rush_case) -> None:
    model = load_predictor(predictor)
    reason = reason_case(rush_case, model, FAST)
    assert reason.verdict == "policy_failure"
    assert [o.id for o in reason.objects] == ["rusher"], [(o.id, o.b_time, o.min_e) for o in reason.objects]
    b = reason.objects[0].b_time
    # the state at b predicts t + 1 s: the first frame whose future holds the sprint is onset - 1 s
    assert ONSET_S - 1.0 <= b <= ONSET_S + 1e-6
    assert reason.pairs_tested == reason.scores.e.size > 0
    before = reason.scores.time < ONSET_S - 1.0 - 1e-6
    assert (reason.scores.e[before] >= FAST.e_o).all()


def test_constant_velocity_traffic_is_a_casual_disengagement(predictor) -> None:
    model = load_predictor(predictor)
    reason = reason_case(_case(_normal_objects(), "case-casual"), model, FAST)
    assert reason.verdict == "casual"
    assert reason.objects == ()
    assert reason.scores.e.min() >= FAST.e_o


def test_same_case_same_seed_same_reason(predictor, rush_case) -> None:
    model = load_predictor(predictor)
    a, b = (reason_case(rush_case, model, FAST).scores.e for _ in range(2))
    np.testing.assert_array_equal(a, b)


def test_radius_filter_drops_a_far_object(predictor, rush_case) -> None:
    model = load_predictor(predictor)
    far = [("far_rusher", "pedestrian", _sprint(60.0, 60.0, 1.0, 0.0, ONSET_S, 4.0))]
    case = _case([*_normal_objects(), *far], "case-far")
    assert [o.id for o in reason_case(case, model, FAST).objects] == ["far_rusher"]
    near = reason_case(case, model, ReasonConfig(samples=300, radius_m=20.0, n_draws=64))
    assert near.verdict == "casual"
    assert (near.scores.distance_m <= 20.0).all()


# ------------------------------------------------------------------------------ commands


def test_reason_cli_json_one_line_per_case_and_errors_per_file(
    predictor, rush_case, tmp_path, capsys
) -> None:
    good = write_case(rush_case, tmp_path / "rush.mcap")
    casual = write_case(_case(_normal_objects(), "case-casual"), tmp_path / "casual.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    png = tmp_path / "reason.png"
    argv = ["reason", str(good), str(casual), str(bad), "--predictor", str(predictor), "--json"]
    rc = main([*argv, "--samples", "300", "--radius", "none", "--plot", str(png)])
    out = capsys.readouterr().out
    lines = [json.loads(line) for line in out.splitlines()]
    assert rc == 2  # one file failed
    assert [line.get("case_id") for line in lines] == ["case-rush", "case-casual", None]
    rush, cas, err = lines
    (tmp_path / "reasons.jsonl").write_text(out)  # the record reads every line back unchanged
    records = read_reasons(tmp_path / "reasons.jsonl")
    assert [r.to_json() for r in records.values()] == [rush, cas]
    assert set(rush) == {"case_id", "file", "verdict", "d_time", "objects", "reactions"}
    assert rush["file"] == str(good)
    assert rush["verdict"] == "policy_failure"
    assert cas["verdict"] == "casual"
    assert cas["objects"] == []
    (obj,) = rush["objects"]
    assert set(obj) == {"id", "kind", "b_time", "d_time", "min_e", "distance_m"}
    assert obj["id"] == "rusher"
    assert obj["kind"] == "pedestrian"
    assert obj["min_e"] < 1e-4
    assert obj["d_time"] == pytest.approx(rush_case.disengagement_time)
    assert err["file"] == str(bad)
    assert err["error"]
    for cid in ("case-rush", "case-casual"):
        assert (tmp_path / f"reason-{cid}.png").stat().st_size > 10_000


def test_reason_cli_names_a_missing_predictor(rush_case, tmp_path, capsys) -> None:
    good = write_case(rush_case, tmp_path / "rush.mcap")
    assert main(["reason", str(good), "--predictor", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in capsys.readouterr().err


def _labelled_folder(folder, rush_case) -> None:
    """A `drarl generate`-like folder: the rush case and a casual one, with their labels."""
    labels = [
        CaseLabel("case-rush", "pedestrian_rush", "cases/rush.mcap", (ReasonObject("rusher", ONSET_S),)),
        CaseLabel("case-casual", "casual", "cases/casual.mcap"),
    ]
    (folder / "cases").mkdir()
    write_case(rush_case, folder / "cases/rush.mcap")
    write_case(_case(_normal_objects(), "case-casual"), folder / "cases/casual.mcap")
    write_labels(folder / "labels.jsonl", labels)


def test_eval_reasoning_against_labels(predictor, rush_case, tmp_path, capsys) -> None:
    _labelled_folder(tmp_path, rush_case)
    result = eval_reasoning(tmp_path, load_predictor(predictor), FAST, progress=False)
    rush = result["by_radius"]["all"]["pedestrian_rush"]
    assert rush["recall"] == 1.0
    assert rush["precision"] == 1.0
    assert rush["onset_within_1s"] == 1.0
    assert result["by_radius"]["all"]["casual"]["casual_rate"] == 1.0
    # the ego passes within 20 m of the rusher: the filter keeps it
    assert result["by_radius"]["20m"]["pedestrian_rush"]["recall"] == 1.0
    two = eval_reasoning(tmp_path, None, FAST, progress=False, workers=2, predictor_path=predictor)
    assert two["cases"] == result["cases"]  # the same outcomes from two worker processes
    rc = main(["eval-reasoning", str(tmp_path), "--predictor", str(predictor), "--samples", "300", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    rules = ("", " paper-rule", " with-reactions")
    assert set(out["by_radius"]) == {f"{r}{rule}" for r in ("all", "20m") for rule in rules}
    assert out["by_radius"]["all"]["casual"]["cases"] == 1


def test_the_operating_curve_reuses_the_scores_and_spans_the_thresholds(
    predictor, rush_case, tmp_path, capsys
) -> None:
    """--sweep: every (e_o, persistence) point from one scoring; the default point equals the
    plain row, a persistence longer than any case flags nothing (all casual, recall 0), and the
    files are written."""
    from drarl_sumo.experiments.reasoning_eval import format_curve, operating_curve, sweep_key

    _labelled_folder(tmp_path, rush_case)
    sweep = ((FAST.e_o, 10_000), (FAST.e_o, FAST.persistence))
    result = eval_reasoning(tmp_path, load_predictor(predictor), FAST, progress=False, sweep=sweep)
    assert result["cases"][sweep_key(None, FAST.e_o, FAST.persistence)] == result["cases"]["all"]
    rows = operating_curve([result], [None, 20.0], sweep)
    assert len(rows) == 4
    none_flagged = next(r for r in rows if r["persistence"] == 10_000 and r["radius"] == "all")
    assert none_flagged["casual_casual"] == 1.0
    assert none_flagged["recall"] == 0.0
    default = next(r for r in rows if r["persistence"] == FAST.persistence and r["radius"] == "all")
    assert default["recall"] == 1.0
    line = f"| raw | all | {FAST.e_o:g} | {FAST.persistence} | 100.0 % | 100.0 % / 100.0 % |"
    assert line in format_curve(rows)
    out = tmp_path / "curve"
    argv = [
        "eval-reasoning",
        str(tmp_path),
        str(tmp_path),
        "--sweep",
        "--sweep-e-o",
        "1e-6",
        "--sweep-persistence",
        "2",
    ]
    rc = main([*argv, "--predictor", str(predictor), "--samples", "300", "--out", str(out), "--quiet"])
    assert rc == 0
    assert (out / "curve.png").stat().st_size > 10_000
    assert len(json.loads((out / "curve.json").read_text())["rows"]) == 2  # 2 radii x 1 point
    # each folder's whole result too (the same folder twice: numbered)
    whole = json.loads((out / f"1-{tmp_path.name}.json").read_text())
    assert whole["by_radius"]["20m e_o=1e-06 p=2"]["pedestrian_rush"]["cases"] == 1
    assert (out / f"0-{tmp_path.name}.json").is_file()
    assert main(["eval-reasoning", str(tmp_path), str(tmp_path), "--predictor", str(predictor)]) == 2
    assert "only with --sweep" in capsys.readouterr().err


def test_the_operating_point_is_the_one_closest_to_every_target() -> None:
    from drarl_sumo.experiments.reasoning_eval import closest_to_targets, target_score

    def row(radius, casual, recall, **kw):
        return {"radius": radius, "casual_casual": casual, "pedestrian_rush_recall": recall, **kw}

    rows = [
        row("20m", 0.999, 0.50),  # casual met, recall far off: 0.50 / 0.95
        row("20m", 0.95, 0.90),  # both a little short: the best
        row("20m", 0.90, 0.99),
        row("all", 1.0, 1.0),  # another radius
        {"radius": "20m"},  # nothing measured
    ]
    assert closest_to_targets(rows) is rows[1]
    assert target_score(rows[1]) == pytest.approx(0.90 / 0.95)
    assert target_score(rows[3]) >= 1.0
    assert closest_to_targets(rows, "all") is rows[3]
    assert closest_to_targets([{"radius": "20m"}]) is None


def test_summary_counts_false_flags_and_onset_errors() -> None:
    from drarl_sumo.reasoning.reason import ObjectReason

    label = CaseLabel("c1", "cut_in", "c1.mcap", (ReasonObject("v1", 10.0),))
    flags = [
        ObjectReason("v1", "vehicle", 8.5, 12.0, 1e-9, 4.0),
        ObjectReason("v2", "vehicle", 11.0, 12.0, 1e-5, 9.0),
    ]
    missed = CaseLabel("c2", "cut_in", "c2.mcap", (ReasonObject("v7", 3.0),))
    s = summarise([case_outcome(label, flags), case_outcome(missed, [])])["cut_in"]
    assert s["recall"] == 0.5
    assert s["precision"] == 0.5
    assert s["onset_within_1s"] == 0.0
    assert s["onset_error_median_s"] == pytest.approx(1.5)
    assert s["casual_rate"] == 0.5
    assert s["only_truth_flagged"] == 0.0


def test_calibration_on_held_out_normal_history(predictor, tmp_path, capsys) -> None:
    from drarl_sumo.history import HistoryWriter
    from drarl_sumo.reasoning.calibrate import calibrate

    with HistoryWriter(tmp_path / "history") as w:
        for ep in _episodes(5, 20):
            w.add(ep)
    result = calibrate([tmp_path / "history"], predictor, samples=300, max_pairs=150, progress=False)
    assert result["pairs"] == 150
    assert result["pairs_available"] > 150
    table = result["all"]["table"]
    rates = [row["rate"] for row in table]
    assert rates == sorted(rates)  # a larger threshold never flags fewer pairs
    at_paper = next(row for row in table if row["e_o"] == 1e-4)
    assert at_paper["rate"] < 0.01  # normal constant-velocity motion is in distribution
    assert set(result["per_kind"]) == {"vehicle", "pedestrian"}
    rc = main(
        [
            "predictor",
            "calibrate",
            "--history",
            str(tmp_path / "history"),
            "--predictor",
            str(predictor),
            "--samples",
            "300",
            "--max-pairs",
            "100",
            "--quiet",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "100 held-out normal pairs" in out
    assert "1e-04" in out


def test_a_fitted_tail_calibration_becomes_the_predictors_and_flags_at_e_o(
    predictor, rush_case, tmp_path, capsys
) -> None:
    import shutil

    from drarl_sumo.history import HistoryWriter
    from drarl_sumo.reasoning.calibrate import calibrate

    for name, seed in (("fit", 7), ("measure", 8)):
        with HistoryWriter(tmp_path / name) as w:
            for ep in _episodes(seed, 30):
                w.add(ep)
    folder = tmp_path / "predictor"
    folder.mkdir()
    shutil.copy(predictor, folder / "predictor.pt")  # the module's predictor stays uncalibrated
    args = ["predictor", "calibrate", "--predictor", str(folder), "--samples", "300", "--quiet"]
    fit_args = ["--history", str(tmp_path / "fit"), "--max-pairs", "600", "--min-pairs", "100"]
    assert main([*args, *fit_args, "--fit", str(folder / "calibration.json")]) == 0
    assert "tail calibration (pedestrian@1" in capsys.readouterr().out
    model = load_predictor(folder / "predictor.pt")
    assert set(model.calibration.groups) == {f"{k}@{s}" for k in ("pedestrian", "vehicle") for s in (1, 2)}
    assert load_predictor(predictor).calibration is None

    # other normal pairs: the calibrated score flags about the share e_o, the raw one does not
    result = calibrate(
        [tmp_path / "measure"],
        folder / "predictor.pt",
        samples=300,
        max_pairs=600,
        split="all",
        steps=(2, 1),
        progress=False,
    )
    for step in ("1", "2"):
        rates = {r["e_o"]: r["rate"] for r in result["steps"][step]["calibrated"]["all"]["table"]}
        assert 0.1 / 2.5 < rates[0.1] < 0.1 * 2.5, (step, rates)
        assert rates[0.01] < 0.05
    assert main([*args, "--history", str(tmp_path / "measure"), "--split", "all", "--max-pairs", "50"]) == 0
    assert "calibrated e" in capsys.readouterr().out

    config = ReasonConfig(samples=300, radius_m=None, e_o=0.01, calibrated=True)
    assert (
        reason_case(rush_case, model, ReasonConfig(samples=300, radius_m=None)).scores.e_raw is None
    )  # off by default
    reason = reason_case(rush_case, model, config)
    assert [o.id for o in reason.objects] == ["rusher"]
    n = min(g.pairs for g in model.calibration.groups.values())
    assert reason.scores.e.min() >= 1 / (n + 1) - 1e-12  # p-values: nothing below the conformal floor
    raw = reason_case(rush_case, model, dataclasses.replace(config, calibrated=False))
    assert raw.scores.e.min() < reason.scores.e.min()
    assert reason_case(_case(_normal_objects(), "case-casual"), model, config).verdict == "casual"
    with pytest.raises(ConfigError, match=r"samples.*--no-calibration"):
        reason_case(rush_case, model, dataclasses.replace(config, samples=200))
    # the evaluation and the operating curve report the raw scores of the same pairs next to them
    from drarl_sumo.experiments.reasoning_eval import operating_curve

    labelled = tmp_path / "labelled"
    labelled.mkdir()
    _labelled_folder(labelled, rush_case)
    sweep = ((0.01, 2), (0.01, 10_000))
    both = eval_reasoning(labelled, model, config, progress=False, sweep=sweep)
    assert both["settings"]["calibrated"] is True
    # with worker processes (no model here: each loads the file) the same rows, and it says so
    two = eval_reasoning(
        labelled, None, config, progress=False, sweep=sweep, workers=2, predictor_path=folder / "predictor.pt"
    )
    assert two["settings"]["calibrated"] is True
    assert two["cases"] == both["cases"]
    plain = eval_reasoning(
        labelled, load_predictor(predictor), dataclasses.replace(config, calibrated=False), progress=False
    )
    assert plain["settings"]["calibrated"] is False
    for key, outcomes in plain["cases"].items():
        assert both["cases"][f"raw {key}"] == outcomes
    assert both["by_radius"]["all"]["pedestrian_rush"]["recall"] == 1.0
    rows = operating_curve([both], [None], sweep)
    assert [(r["scores"], r["persistence"]) for r in rows] == [
        ("calibrated", 2),
        ("calibrated", 10_000),
        ("raw", 2),
        ("raw", 10_000),
    ]
    path = write_case(rush_case, tmp_path / "rush.mcap")
    base = ["reason", str(path), "--predictor", str(folder), "--samples", "300", "--radius", "none", "--json"]
    base.append("--calibration")
    assert main([*base, "--samples", "200"]) == 2
    assert "--no-calibration" in capsys.readouterr().err
    assert main([*base, "--samples", "200", "--no-calibration"]) == 0
    assert json.loads(capsys.readouterr().out)["verdict"] == "policy_failure"


def test_the_last_second_is_tested_at_the_logged_step(predictor, rush_case) -> None:
    model = load_predictor(predictor)
    gamma = model.config.gamma
    short = reason_case(rush_case, model, FAST).scores
    paper = reason_case(rush_case, model, dataclasses.replace(FAST, short_horizon=False)).scores
    d = rush_case.disengagement_time
    last = np.isclose(short.time, d - 0.5)
    assert last.any()
    assert (short.horizon_steps[last] == 1).all()
    assert (short.horizon_steps[~last] == gamma).all()
    assert not np.isclose(paper.time, d - 0.5).any()
    assert (paper.horizon_steps == gamma).all()
    # the step-1 target is the real displacement 0.5 s ahead: the real point is where the object is at d
    row = rush_case.objects.ids.index("rusher")
    k = np.flatnonzero(last & (short.object_row == row))[0]
    kd = rush_case.disengagement_frame
    assert short.real[k] == pytest.approx([rush_case.objects.x[row, kd], rush_case.objects.y[row, kd]])


def test_the_shipped_predictor_loads_with_the_paper_settings() -> None:
    from drarl_sumo.reasoning.shipped import resolve_predictor

    model = load_predictor(resolve_predictor("original"))
    assert model.config.gamma == 2
    assert model.features.frame_s == pytest.approx(0.5)
    assert model.metrics["fde_best_of_20"] < model.metrics["fde_constant_velocity"]


def test_vehicles_get_their_own_kernel_floor() -> None:
    from drarl_sumo.reasoning.features import KINDS

    kinds = np.array([KINDS.index(k) for k in ("vehicle", "pedestrian", "cyclist", "static")])
    one = ReasonConfig(vehicle_min_kernel_std_m=None).kernel_floor_m(kinds)
    np.testing.assert_array_equal(one, np.full(4, 0.01))
    floors = ReasonConfig().kernel_floor_m(kinds)  # the default: 10 cm for vehicles
    np.testing.assert_array_equal(floors, [0.1, 0.01, 0.01, 0.01])


def _flag(oid: str, b: float) -> ObjectReason:
    return ObjectReason(id=oid, kind="vehicle", b_time=b, d_time=T * DT, min_e=1e-9, distance_m=5.0)


def test_a_later_abnormal_object_near_an_earlier_one_is_its_reaction() -> None:
    """The car behind a cut-in brakes hard 1 s later: it reacts, it is not the reason."""
    objects = [
        ("cutter", "vehicle", _cv(T, 0.0, 0.0, 8.0, 0.0)),
        ("behind", "vehicle", _cv(T, -12.0, 0.0, 8.0, 0.0)),  # 12 m behind the cutter
        ("far", "vehicle", _cv(T, 0.0, 60.0, 8.0, 0.0)),  # 60 m away: on its own
    ]
    case = _case(objects, "case-react")
    flagged = (_flag("behind", 5.0), _flag("cutter", 4.0), _flag("far", 6.0))
    reasons, reactions = split_reactions(case, flagged, 20.0)
    assert [o.id for o in reasons] == ["cutter", "far"]
    assert [(o.id, o.reaction_to) for o in reactions] == [("behind", "cutter")]
    assert reactions[0].to_json()["reaction_to"] == "cutter"
    # a tighter radius, or none at all, makes every flagged object a reason
    assert len(split_reactions(case, flagged, 5.0)[0]) == 3
    assert split_reactions(case, flagged, None) == (flagged, ())
    # the same onset: no one reacts to the other
    same = (_flag("cutter", 4.0), _flag("behind", 4.0))
    assert len(split_reactions(case, same, 20.0)[0]) == 2
