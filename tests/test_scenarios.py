"""Scenario families: specs, the pseudo safety driver, generation, labels and closed-loop suites.

Pure parts are tested in this process; everything that runs SUMO runs in a spawned process
(:func:`sumo_isolation.run_isolated`). Generation tests use 1-2 cases per family.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from sumo_isolation import run_isolated, run_isolated_within

from drarl_sumo import cli
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.scenarios.actors import RushActor, time_to_cover
from drarl_sumo.scenarios.driver import (
    DriverConfig,
    PseudoSafetyDriver,
    Takeover,
    debris_ahead_m,
    time_to_collision,
)
from drarl_sumo.scenarios.generate import opaque_case_id, summarise
from drarl_sumo.scenarios.labels import CaseLabel, ReasonObject, read_labels, write_labels
from drarl_sumo.scenarios.runner import POST_TAKEOVER_S, ScenarioResult, accept
from drarl_sumo.scenarios.spec import FamilySpec, ScenarioSpec, family_names, load_family
from drarl_sumo.sim.ego import ReferenceLine

FAMILIES = ("pedestrian_rush", "cut_in", "casual", "non_policy", "pedestrian_rush_mild", "cut_in_mild")


# ----------------------------------------------------------------------------- specs
def test_every_family_of_the_issue_ships_and_draws_its_net_and_route() -> None:
    assert set(FAMILIES) <= set(family_names())
    rng = np.random.default_rng(0)
    for name in FAMILIES:
        fam = load_family(name)
        for _ in range(5):
            spec = ScenarioSpec.draw(fam, rng, "c")
            assert spec.net in ("intersection", "two_lane_road")
            assert spec.ego_route
            assert "net" not in spec.params
            assert json.loads(json.dumps(spec.to_json())) == spec.to_json()
    # the by-tables apply to the value drawn: pedestrians rush from the near kerb only
    rush = load_family("pedestrian_rush")
    draws = [rush.sample(np.random.default_rng(s)) for s in range(40)]
    assert {d["kind"] for d in draws} == {"pedestrian", "cyclist"}
    assert all(d["side"] == "near" for d in draws if d["kind"] == "pedestrian")
    assert all(2.5 <= d["rush_speed_mps"] <= 3.5 for d in draws if d["kind"] == "pedestrian")
    assert all(4.5 <= d["rush_speed_mps"] <= 6.5 for d in draws if d["kind"] == "cyclist")


def test_drawing_is_seeded_and_spec_files_round_trip(tmp_path: Path) -> None:
    fam = load_family("cut_in")
    a = [ScenarioSpec.draw(fam, np.random.default_rng(3), f"c{i}") for i in range(3)]
    b = [ScenarioSpec.draw(fam, np.random.default_rng(3), f"c{i}") for i in range(3)]
    assert a == b
    path = a[0].write(tmp_path / "s.json")
    assert ScenarioSpec.read(path) == a[0]


def test_bad_family_files_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown scenario family 'nope'"):
        load_family("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text('family = "x"\nactor = "teleport"\n[params]\nnet = ["intersection"]\n')
    with pytest.raises(ConfigError, match="actor must be one of"):
        load_family(bad)
    bad.write_text('family = "x"\nactor = "none"\n[params]\nnet = ["intersection"]\nspeed = [3.0, 1.0]\n')
    with pytest.raises(ConfigError, match=r"x\.params\.speed: range \[lo, hi\] needs lo <= hi"):
        load_family(bad).sample(np.random.default_rng(0))
    no_route = FamilySpec(name="x", actor="none", mild=False, record_s=5.0, params={"net": ["intersection"]})
    with pytest.raises(ConfigError, match="draws no 'ego_route'"):
        no_route.sample(np.random.default_rng(0))
    with pytest.raises(ConfigError, match=r"not a drarl\.scenario/1"):
        ScenarioSpec.from_json({"case_id": "c"})


def test_case_ids_are_opaque_and_unique() -> None:
    ids = {
        opaque_case_id(f, s, i, p)
        for f in FAMILIES
        for s in (0, 1)
        for i in range(20)
        for p in ("original", "x.pt")
    }
    assert len(ids) == len(FAMILIES) * 2 * 20 * 2
    assert all(re.fullmatch(r"case-[0-9a-f]{16}", cid) for cid in ids)
    # a human safety driver's dataset of the same seed has other ids (the service keeps both);
    # the instant driver keeps the ids the datasets always had
    assert opaque_case_id("cut_in", 1, 0, driver="human") != opaque_case_id("cut_in", 1, 0)
    assert opaque_case_id("cut_in", 1, 0, driver="instant") == opaque_case_id("cut_in", 1, 0)


def test_families_must_draw_what_their_actor_reads(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'family = "x"\nactor = "debris"\n[params]\nnet = ["intersection"]\nego_route = ["straight"]\n'
    )
    with pytest.raises(ConfigError, match=r"draws no \['appear_ahead_m', 'debris_s_m'\]"):
        load_family(bad).sample(np.random.default_rng(0))
    bad.write_text('family = "x"\nactor = "none"\nmild = "false"\n[params]\nnet = ["intersection"]\n')
    with pytest.raises(ConfigError, match="mild must be true or false"):
        load_family(bad)


# ---------------------------------------------------------------------------- driver
def _obj(x: float, y: float, yaw: float = 0.0, vx: float = 0.0, vy: float = 0.0, length: float = 4.5):
    return tuple(np.array([v]) for v in (x, y, yaw, length, 1.8, vx, vy))


def test_time_to_collision_of_constant_velocity_boxes() -> None:
    ego = (0.0, 0.0, 0.0, 4.5, 1.8)
    # a stopped car 14.5 m ahead (centres; 10 m bumper gap) at 10 m/s: contact after 1.0 s
    assert time_to_collision(ego, (10.0, 0.0), _obj(14.5, 0.0), 3.0, 0.1)[0] == pytest.approx(1.0)
    # the same car in the next lane never touches
    assert math.isinf(time_to_collision(ego, (10.0, 0.0), _obj(14.5, 3.5), 3.0, 0.1)[0])
    # already overlapping: 0
    assert time_to_collision(ego, (0.0, 0.0), _obj(2.0, 0.5), 3.0, 0.1)[0] == 0.0
    # a pedestrian walking into the ego's path from the right
    ttc = time_to_collision(ego, (8.0, 0.0), _obj(8.0, -3.0, yaw=math.pi / 2, vy=3.0, length=0.3), 3.0, 0.1)
    assert 0.5 < ttc[0] < 1.2


def test_driver_takes_over_for_imminent_collisions_but_not_for_cars_behind() -> None:
    driver = PseudoSafetyDriver(DriverConfig(ttc_threshold_s=1.0))
    ego = (0.0, 0.0, 0.0, 4.5, 1.8)
    ahead = (("car",), _obj(12.0, 0.0))
    tk = driver.check(5.0, ego, (10.0, 0.0), ahead)
    assert tk is not None
    assert (tk.kind, tk.object_id) == ("policy_failure", "car")
    assert driver.check(5.0, ego, (10.0, 0.0), (("car",), _obj(40.0, 0.0))) is None
    # a faster car closing in from behind is that car's to avoid
    behind = (("rear",), _obj(-8.0, 0.0, vx=20.0))
    assert driver.check(5.0, ego, (5.0, 0.0), behind) is None
    # about to hit something the policy cannot perceive: a non-policy takeover
    tk = driver.check(5.0, ego, (10.0, 0.0), ahead, unperceived=frozenset({"car"}))
    assert tk is not None
    assert tk.kind == "non_policy"


def test_a_human_driver_takes_over_one_reaction_time_after_the_trigger() -> None:
    """The human-like driver (issue 15): the trigger is remembered, the takeover comes a drawn
    perception-reaction time later, even if the danger has changed meanwhile; the instant driver
    draws nothing and takes over at the trigger; a casual takeover is never delayed."""
    ego = (0.0, 0.0, 0.0, 4.5, 1.8)
    ahead = (("car",), _obj(12.0, 0.0))
    gone = (("car",), _obj(40.0, 0.0))
    human = DriverConfig(reaction="human")
    draws = [human.draw_reaction_s(np.random.default_rng(s)) for s in range(400)]
    assert 0.9 < float(np.median(draws)) < 1.1
    assert min(draws) >= human.reaction_min_s
    assert max(draws) <= human.reaction_max_s
    driver = PseudoSafetyDriver(human, rng=np.random.default_rng(3))
    delay = driver.reaction_s
    assert driver.check(5.0, ego, (10.0, 0.0), ahead) is None  # seen, not yet acted on
    assert driver.check(5.0 + delay - 0.05, ego, (10.0, 0.0), gone) is None
    tk = driver.check(5.0 + delay, ego, (10.0, 0.0), gone)
    assert tk is not None
    assert (tk.kind, tk.object_id, tk.trigger_time_s) == ("policy_failure", "car", 5.0)
    assert tk.time_s == pytest.approx(5.0 + delay)
    rng = np.random.default_rng(7)
    instant = PseudoSafetyDriver(DriverConfig(), rng=rng)
    assert instant.reaction_s == 0.0
    assert rng.standard_normal() == np.random.default_rng(7).standard_normal()  # no draw taken
    assert instant.check(5.0, ego, (10.0, 0.0), ahead).time_s == 5.0
    casual = PseudoSafetyDriver(human, casual_time_s=3.0, rng=np.random.default_rng(1))
    none = ((), tuple(np.zeros(0) for _ in range(7)))
    assert casual.check(3.0, ego, (10.0, 0.0), none).kind == "casual"
    with pytest.raises(ConfigError, match="reaction"):
        DriverConfig(reaction="sleepy")


def test_occupancy_planner_stops_for_debris_in_the_corridor_only() -> None:
    ref = ReferenceLine([[0.0, 0.0], [200.0, 0.0]])
    cfg = DriverConfig()
    debris = tuple(np.array([v]) for v in (50.0, 0.3, 0.0, 0.8, 0.8))
    assert debris_ahead_m(ref, 20.0, 1.8, debris, cfg) == pytest.approx(29.5, abs=cfg.cell_m)
    # the corridor is the ego's width + 0.3 m on each side, centred on the path
    for lateral, inside in ((1.45, True), (-1.45, True), (1.75, False), (-1.75, False), (3.0, False)):
        box = tuple(np.array([v]) for v in (50.0, lateral, 0.0, 0.8, 0.8))
        assert math.isfinite(debris_ahead_m(ref, 20.0, 1.8, box, cfg)) == inside, lateral
    driver = PseudoSafetyDriver(cfg)
    ego = (17.75, 0.0, 0.0, 4.5, 1.8)
    none = ((), tuple(np.zeros(0) for _ in range(7)))
    # 29.5 m ahead at 10 m/s: stopping needs 100/6 + 6 = 22.7 m, not yet
    assert (
        driver.check(1.0, ego, (10.0, 0.0), none, reference=ref, ego_s=20.0, speed_mps=10.0, debris=debris)
        is None
    )
    tk = driver.check(1.0, ego, (12.0, 0.0), none, reference=ref, ego_s=20.0, speed_mps=12.0, debris=debris)
    assert tk is not None
    assert tk.kind == "non_policy"


def test_casual_takeover_comes_at_its_time() -> None:
    driver = PseudoSafetyDriver(casual_time_s=30.0)
    ego, none = (0.0, 0.0, 0.0, 4.5, 1.8), ((), tuple(np.zeros(0) for _ in range(7)))
    assert driver.check(29.9, ego, (5.0, 0.0), none) is None
    tk = driver.check(30.0, ego, (5.0, 0.0), none)
    assert tk is not None
    assert tk.kind == "casual"


def test_time_to_cover_matches_the_kinematics() -> None:
    assert time_to_cover(1.0, 2.0, 10.0) == pytest.approx(1.0)  # 1 m at 2 m/s^2 from rest
    assert time_to_cover(10.0, 2.0, 2.0) == pytest.approx(1.0 + 9.0 / 2.0)  # 1 m to top speed, then 9 m
    assert time_to_cover(0.0, 2.0, 2.0) == 0.0


def _rush_trigger(gap_m: float, v_mps: float, judged_mps: float | None) -> RushActor:
    """A rush actor's onset test alone (no SUMO): the ego ``gap_m`` before the conflict at ``v_mps``."""
    from types import SimpleNamespace

    actor = object.__new__(RushActor)
    actor.p = {"arrival_offset_s": 0.0}
    actor.t_reach, actor.s_conflict = 1.0, 100.0
    actor.lead_s = actor.t_reach  # + arrival_offset_s
    actor.onset_gap_m = None if judged_mps is None else judged_mps * actor.t_reach
    state = SimpleNamespace(s=100.0 - gap_m - 2.0, v_s=v_mps)
    actor.ego = SimpleNamespace(state=state, length_m=4.0)  # type: ignore[assignment]
    return actor


def test_the_rusher_judges_the_gap_by_distance_so_a_slower_ego_gets_more_time() -> None:
    # judged at 10 m/s with 1 s to reach the path: it goes when the ego is 10 m away, at any speed
    for v in (2.0, 6.0, 14.0):
        assert _rush_trigger(9.9, v, 10.0).onset_due()
        assert not _rush_trigger(10.5, v, 10.0).onset_due()
    assert not _rush_trigger(-0.5, 10.0, 10.0).onset_due(), "the ego is past the crossing"
    # the old trigger (a spec without judged_speed_mps) adapts to the speed: 1 s to arrival
    assert _rush_trigger(9.9, 10.0, None).onset_due()
    assert not _rush_trigger(9.9, 6.0, None).onset_due()
    assert _rush_trigger(5.9, 6.0, None).onset_due()
    # both rush families draw the judged speed
    for fam in ("pedestrian_rush", "pedestrian_rush_mild"):
        draws = [load_family(fam).sample(np.random.default_rng(s)) for s in range(20)]
        assert all(8.0 <= d["judged_speed_mps"] <= 12.0 for d in draws)


def _result(family: str, takeover: Takeover | None, onset: float | None, actor: str | None = "bg_ped3"):
    spec = ScenarioSpec.draw(load_family(family), np.random.default_rng(0), "c")
    return ScenarioResult(spec, "takeover", 0.0, 10, takeover, onset, record=object(), actor_id=actor)  # type: ignore[arg-type]


def test_a_collision_while_the_human_driver_reacts_is_the_triggers_disengagement() -> None:
    """The defect the first human-driver datasets had: a collision inside the reaction time was
    recorded as an anonymous policy failure, so generation rejected it as "another object" (the
    cut_in set kept 71 of 413 draws, 236 rejected so). It is the disengagement of the trigger the
    driver was reacting to: its kind, its object, its trigger time."""
    from drarl_sumo.scenarios.runner import ScenarioEnv

    env = object.__new__(ScenarioEnv)  # no SUMO: only the outcome hook is exercised
    env.mode, env.takeover = "generate", None
    env.safety_driver = PseudoSafetyDriver(DriverConfig(reaction="human"), rng=np.random.default_rng(3))
    ego = (0.0, 0.0, 0.0, 4.5, 1.8)
    ahead = (("bg_ped3",), _obj(6.0, 0.0))

    class Snap:
        time_s = 50.0

    env._check_driver = lambda snap: env.safety_driver.check(snap.time_s, ego, (10.0, 0.0), ahead)
    assert env._scenario_outcome(Snap, "") == ""  # seen at 50.0 s, not yet acted on
    assert env.safety_driver.pending is not None
    Snap.time_s = 50.0 + env.safety_driver.reaction_s / 2
    assert env._scenario_outcome(Snap, "collision") == "collision"
    tk = env.takeover
    assert (tk.kind, tk.object_id, tk.trigger_time_s, tk.time_s) == (
        "policy_failure",
        "bg_ped3",
        50.0,
        Snap.time_s,
    )
    assert accept(_result("pedestrian_rush", tk, 49.0))
    # without a trigger seen (an instant driver always sees one first) it stays anonymous
    env.takeover = None
    env.safety_driver = PseudoSafetyDriver(DriverConfig())
    env._check_driver = lambda snap: None
    env._scenario_outcome(Snap, "collision")
    assert (env.takeover.kind, env.takeover.object_id) == ("policy_failure", None)


def test_accept_keeps_only_disengagements_of_the_family() -> None:
    rush = "pedestrian_rush"
    assert accept(_result(rush, Takeover(50.0, "policy_failure", "bg_ped3", 0.5), 49.0))
    assert not accept(_result(rush, Takeover(50.0, "policy_failure", "bg_veh9", 0.5), 49.0)), "another object"
    assert not accept(_result(rush, Takeover(48.0, "policy_failure", "bg_ped3", 0.5), 49.0)), (
        "before the onset"
    )
    assert not accept(_result(rush, Takeover(80.0, "policy_failure", "bg_ped3", 0.5), 49.0)), (
        "onset not in the case"
    )
    assert not accept(_result(rush, None, 49.0)), "the policy coped"
    assert accept(_result("casual", Takeover(30.0, "casual"), None, None))
    assert not accept(_result("casual", Takeover(30.0, "policy_failure", "bg_veh1", 0.3), None, None))
    assert accept(_result("non_policy", Takeover(30.0, "non_policy", "bg_debris4", 0.6), None, None))
    assert accept(_result("pedestrian_rush_mild", None, 40.0))
    assert not accept(_result("pedestrian_rush_mild", None, None)), "the mild manoeuvre never happened"


# ---------------------------------------------------------------------------- labels
def test_labels_round_trip_and_bad_lines_are_named(tmp_path: Path) -> None:
    labels = [
        CaseLabel("a", "pedestrian_rush", "cases/a.mcap", (ReasonObject("bg_ped3", 12.5),)),
        CaseLabel("b", "casual", "cases/b.mcap"),
    ]
    path = write_labels(tmp_path / "labels.jsonl", labels)
    assert read_labels(tmp_path) == labels
    assert json.loads(path.read_text().splitlines()[1])["reason_objects"] == []
    path.write_text(
        path.read_text() + '{"case_id": "c", "family": "x", "file": "f", "reason_objects": [{"id": 3}]}\n'
    )
    with pytest.raises(CaseFormatError, match=r"labels\.jsonl:3: reason_objects\[0\]"):
        read_labels(path)
    with pytest.raises(CaseFormatError, match="cannot read labels"):
        read_labels(tmp_path / "missing.jsonl")


def test_suite_summary_counts_failures() -> None:
    rows = [
        {"family": "cut_in", "outcome": "collision", "reward": -9.0, "takeover": True, "failed": True},
        {"family": "cut_in", "outcome": "passed", "reward": 7.0, "takeover": True, "failed": True},
        {"family": "cut_in", "outcome": "passed", "reward": 8.0, "takeover": False, "failed": False},
    ]
    out = summarise(rows)
    assert out["episodes"] == 3
    assert out["collision_rate"] == pytest.approx(1 / 3)
    assert out["pass_rate"] == pytest.approx(2 / 3)
    assert out["failure_rate"] == pytest.approx(2 / 3)
    assert out["mean_reward"] == pytest.approx(2.0)
    assert out["per_family"]["cut_in"]["episodes"] == 3


# ---------------------------------------------------------------- generation (SUMO)
def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def generate_and_check(family: str, n: int, seed: int, out: str) -> dict:
    """Generate through the CLI and read everything back (runs in a spawned process)."""
    from drarl_sumo.mcap_io import read_case

    code = cli.main(["generate", family, "--n", str(n), "--seed", str(seed), "--out", out, "--quiet"])
    again = cli.main(["generate", family, "--n", str(n), "--seed", str(seed), "--out", out, "--quiet"])
    folder = Path(out)
    labels = read_labels(folder)
    cases = []
    for lab in labels:
        case = read_case(folder / lab.file)
        cases.append(
            {
                "case_id": case.case_id,
                "ids": list(case.objects.ids),
                "t0": float(case.t[0]),
                "t1": float(case.t[-1]),
                "d": case.disengagement_time,
                "frames": case.num_frames,
                "source": case.source,
                "vehicle_id": case.vehicle_id,
            }
        )
    return {
        "code": code,
        "again_code": again,
        "labels": [lab.to_json() for lab in labels],
        "cases": cases,
        "specs": sorted(p.name for p in (folder / "specs").glob("*.json")),
        "report": json.loads((folder / "generate.json").read_text()),
        "digest": _digest(folder),
    }


def generate_many(jobs: list[tuple[str, int, int, str]]) -> list[dict]:
    """:func:`generate_and_check` for each ``(family, n, seed, out)``, in one spawned process
    (one start-up for all: each generation opens and closes its own SUMO)."""
    return [generate_and_check(*job) for job in jobs]


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    root = tmp_path_factory.mktemp("gen")
    jobs = [(f, 2 if f in ("pedestrian_rush", "casual") else 1, 5, str(root / f)) for f in FAMILIES]
    out = {}
    for (family, *_, folder), result in zip(
        jobs, run_isolated_within(300.0, generate_many, jobs), strict=True
    ):
        out[family] = {**result, "folder": folder}
    return out


@pytest.fixture(scope="module")
def regenerated(generated: dict[str, dict], tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """The two abnormal families generated again with the same seed, and pedestrian_rush with another."""
    root = tmp_path_factory.mktemp("again")
    jobs = [(f, len(generated[f]["labels"]), 5, str(root / f)) for f in ("pedestrian_rush", "cut_in")]
    jobs.append(("pedestrian_rush", 1, 6, str(root / "other")))
    again = run_isolated_within(300.0, generate_many, jobs)
    return {"pedestrian_rush": again[0], "cut_in": again[1], "other": again[2]}


@pytest.mark.parametrize("family", FAMILIES)
def test_generate_gives_valid_labelled_cases(generated: dict[str, dict], family: str) -> None:
    g = generated[family]
    assert g["code"] == 0
    n = 2 if family in ("pedestrian_rush", "casual") else 1
    assert len(g["labels"]) == len(g["cases"]) == len(g["specs"]) == n
    assert g["report"]["accepted"] == n
    assert g["report"]["attempts"] >= n
    for lab, case in zip(g["labels"], g["cases"], strict=True):
        assert lab["family"] == family
        assert lab["case_id"] == case["case_id"]
        assert f"{case['case_id']}.json" in g["specs"]
        # nothing in the case tells the answer: opaque id, neutral source, traffic-like object ids
        assert re.fullmatch(r"case-[0-9a-f]{16}", case["case_id"])
        assert case["source"] == "generated"
        assert case["vehicle_id"] == "drarl-original"
        assert all(re.fullmatch(r"bg_(veh|bike|ped|parked|debris)\d+", oid) for oid in case["ids"]), case[
            "ids"
        ]
        assert case["t0"] <= case["d"] <= case["t1"]
        # the recording goes on for POST_TAKEOVER_S after the takeover (less when a collision ends it)
        assert 0.0 <= case["t1"] - case["d"] <= POST_TAKEOVER_S + 1e-6
        assert case["frames"] <= 201 + round(POST_TAKEOVER_S / 0.1)  # record_s = 20 s at 0.1 s
        if family in ("pedestrian_rush", "cut_in"):
            assert len(lab["reason_objects"]) == 1
            reason = lab["reason_objects"][0]
            assert reason["id"] in case["ids"]
            assert case["t0"] <= reason["onset_time"] < case["d"]
        else:
            assert lab["reason_objects"] == []


def test_generate_refuses_to_mix_datasets(generated: dict[str, dict]) -> None:
    assert generated["casual"]["again_code"] == 2  # a second run into the same folder without --force


@pytest.mark.parametrize("family", ["pedestrian_rush", "cut_in"])
def test_generate_is_deterministic(
    generated: dict[str, dict], regenerated: dict[str, dict], family: str
) -> None:
    assert regenerated[family]["digest"] == generated[family]["digest"]
    other = regenerated["other"]  # another seed, other cases
    assert other["labels"][0]["case_id"] != generated["pedestrian_rush"]["labels"][0]["case_id"]


def suite_json(folder: str) -> tuple[int, dict]:
    """``drarl evaluate-policy --policy original --suite FOLDER --json`` (in a spawned process)."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["evaluate-policy", "--policy", "original", "--suite", folder, "--json"])
    return code, json.loads(buf.getvalue())


def test_suite_reruns_every_case_closed_loop(generated: dict[str, dict]) -> None:
    code, result = run_isolated(suite_json, generated["pedestrian_rush"]["folder"])
    assert code == 0
    for key in ("pass_rate", "collision_rate", "stuck_rate", "mean_reward", "episodes", "takeover_rate"):
        assert key in result
    assert result["episodes"] == 2
    # the cases are disengagements of this very policy: re-run from their specs, it fails again
    # (the closed-loop re-run reproduces the generation run)
    assert result["failure_rate"] == 1.0


def test_evaluate_policy_needs_exactly_one_of_net_and_suite(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert cli.main(["evaluate-policy", "--policy", "original"]) == 2
    assert "exactly one of --net" in capsys.readouterr().err
    assert cli.main(["evaluate-policy", "--policy", "original", "--suite", str(tmp_path)]) == 2
    assert "no scenario specs" in capsys.readouterr().err
    assert cli.main(["generate", "no_such_family", "--out", str(tmp_path)]) == 2
