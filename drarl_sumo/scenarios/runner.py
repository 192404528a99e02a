"""Running one scenario closed-loop: a policy drives, the pseudo safety driver watches.

:class:`ScenarioEnv` is the pretraining :class:`~drarl_sumo.envs.traffic.TrafficEnv` (same
observation, action, reward, random background traffic: the interactive models the policy trained
with) plus the scenario's scripted actor and the pseudo safety driver. Two modes:

- ``generate``: the driver takes over (a collision counts as a takeover at that moment) and
  drives on for :data:`POST_TAKEOVER_S` (braking hard in its lane, as a safety driver does)
  while the recorder keeps running; then the episode ends (outcome ``takeover``, or the
  collision that still happened). The case is the last ``record_s`` seconds before the takeover
  plus those seconds after it: a fleet's recorder does not stop at the takeover, and what the
  abnormal object did right after it is what an imagination env must replay. The reasoning
  looks only up to the takeover.
- ``evaluate``: the driver only watches (its first would-be takeover for a policy failure is
  reported); the episode ends as any traffic episode does (collision | passed | stuck | timeout).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from drarl_sumo.cases import Case
from drarl_sumo.envs.traffic import EpisodeRecord, TrafficEnv, TrafficEnvConfig
from drarl_sumo.errors import ConfigError
from drarl_sumo.scenarios.actors import DebrisActor, OvertakeActor, RushActor
from drarl_sumo.scenarios.driver import DriverConfig, PseudoSafetyDriver, Takeover
from drarl_sumo.scenarios.labels import CaseLabel, ReasonObject
from drarl_sumo.scenarios.spec import ScenarioSpec
from drarl_sumo.sim.session import Snapshot

#: Seconds recorded after the takeover (the driver brakes; everything else goes on as it does).
POST_TAKEOVER_S = 3.0

#: The safety driver's action after a takeover: full braking, no steering.
TAKEOVER_ACTION = np.array([-1.0, 0.0], dtype=np.float32)

#: Creation stamp of generated cases: fixed, so that the same seed gives byte-identical files.
GENERATED_AT = "2026-01-01T00:00:00+00:00"
MODES = ("generate", "evaluate")


class ScenarioEnv(TrafficEnv):
    """A traffic env that plays one :class:`ScenarioSpec` (see the module docstring).

    Args:
        spec: the scenario.
        env_overrides: the policy's TrafficEnvConfig overrides (observation, decision period...).
        mode: ``generate`` or ``evaluate``.
    """

    def __init__(
        self, spec: ScenarioSpec, env_overrides: dict[str, Any] | None = None, mode: str = "generate"
    ):
        super().__init__(_env_config(spec, env_overrides), on_episode_end=self._keep)
        self.load(spec, env_overrides, mode)
        self.record: EpisodeRecord | None = None
        self.takeover: Takeover | None = None
        self.actor: RushActor | OvertakeActor | DebrisActor | None = None
        self.debris_id: str | None = None

    def load(self, spec: ScenarioSpec, env_overrides: dict[str, Any] | None, mode: str) -> None:
        """Play ``spec`` from the next :meth:`reset_scenario` (same net: SUMO stays open)."""
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
        if spec.net != self.config.net:
            raise ConfigError(
                f"scenario {spec.case_id} is on {spec.net!r}, this env runs {self.config.net!r}"
            )
        self.spec, self.mode = spec, mode
        self.driver_config = driver_config(spec)
        self.config = _env_config(spec, env_overrides)
        self.routes = {spec.ego_route: self.layout.ego_route(spec.ego_route)}

    def _keep(self, record: EpisodeRecord) -> None:
        self.record = record

    def reset_scenario(self) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset to the scenario (its seed and route)."""
        return self.reset(seed=self.spec.seed, options={"route": self.spec.ego_route})

    # ----------------------------------------------------------------- hooks
    def _start_scenario(self, rng: np.random.Generator, options: dict[str, Any]) -> None:
        spec, sim, ego = self.spec, self._sim, self._ego
        assert sim is not None
        assert ego is not None
        self.record, self.takeover, self.actor, self.debris_id = None, None, None, None
        casual_at = None
        if spec.actor == "rush":
            self.actor = RushActor(sim, spec.net, ego, spec.params, self._traffic.new_id, mild=spec.mild)
        elif spec.actor == "overtake":
            self.actor = OvertakeActor(sim, ego, spec.params, rng, self._traffic.new_id, mild=spec.mild)
        elif spec.actor == "debris":
            self.actor = DebrisActor(sim, ego, spec.params, self._traffic.new_id)
            self.debris_id = self.actor.id
            self._hidden = frozenset({self.debris_id})
        if "casual_after_s" in spec.params:
            casual_at = sim.time_s + float(spec.params["casual_after_s"])
        self.safety_driver = PseudoSafetyDriver(self.driver_config, casual_time_s=casual_at, rng=rng)

    def _scripted_step(self) -> None:
        if self.actor is not None:
            self.actor.step()

    def _scenario_outcome(self, snap: Snapshot, outcome: str) -> str:
        if self.mode == "evaluate":
            # only watching: the first takeover the policy would have caused (a casual or
            # non-policy one says nothing about the policy, and must not hide a later failure)
            if self.takeover is None:
                tk = self._check_driver(snap)
                if tk is not None and tk.kind == "policy_failure":
                    self.takeover = tk
            return outcome
        if self.takeover is None:
            self.takeover = self._check_driver(snap)
            if self.takeover is None and outcome == "collision":
                # a human driver still reacting to a trigger: the collision is the disengagement
                # of that trigger (its kind and object), not an anonymous one the family rejects
                seen = self.safety_driver.pending
                if seen is None:
                    self.takeover = Takeover(snap.time_s, "policy_failure", ttc_s=0.0)
                else:
                    self.takeover = Takeover(
                        snap.time_s, seen.kind, seen.object_id, 0.0, trigger_time_s=seen.time_s
                    )
            if self.takeover is not None:
                self._record_until = self.takeover.time_s + POST_TAKEOVER_S
        if self.takeover is None or outcome in ("collision", "passed"):
            return outcome
        if outcome in ("stuck", "timeout") or snap.time_s >= self._record_until - 1e-6:
            return "takeover"
        return ""  # the driver drives on, the recorder keeps running

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.mode == "generate" and self.takeover is not None:
            action = TAKEOVER_ACTION  # the safety driver has the wheel
        return super().step(action)

    def _check_driver(self, snap: Snapshot) -> Takeover | None:
        ego = self._ego
        assert ego is not None
        x, y, yaw = ego.pose()
        objects = (snap.ids, (snap.x, snap.y, snap.yaw, snap.length, snap.width, snap.vx, snap.vy))
        debris = None
        if self.debris_id is not None and self.debris_id in snap.ids:
            j = snap.ids.index(self.debris_id)
            debris = tuple(a[j : j + 1] for a in (snap.x, snap.y, snap.yaw, snap.length, snap.width))
        return self.safety_driver.check(
            snap.time_s,
            (x, y, yaw, ego.length_m, ego.width_m),
            ego.velocity(),
            objects,
            reference=self._reference,
            ego_s=ego.state.s + 0.5 * ego.length_m,
            speed_mps=ego.state.v_s,
            debris=debris,
            unperceived=self._hidden,
        )


@dataclass(frozen=True)
class ScenarioResult:
    """One closed-loop run of a scenario."""

    spec: ScenarioSpec
    outcome: str
    reward: float
    steps: int
    takeover: Takeover | None
    onset_time: float | None
    record: EpisodeRecord | None
    actor_id: str | None = None

    @property
    def failed(self) -> bool:
        """Collision, or a takeover for a policy failure."""
        return self.outcome == "collision" or (
            self.takeover is not None and self.takeover.kind == "policy_failure"
        )


def run_scenario(
    spec: ScenarioSpec,
    policy: Callable[[np.ndarray], np.ndarray],
    env_overrides: dict[str, Any] | None = None,
    mode: str = "generate",
    env: ScenarioEnv | None = None,
) -> ScenarioResult:
    """Run ``spec`` once with ``policy`` as the ego.

    Args:
        env: an env to reuse (its SUMO stays open across runs); None opens and closes one.
    """
    own = env is None
    if env is None:
        env = ScenarioEnv(spec, env_overrides, mode)
    else:
        env.load(spec, env_overrides, mode)
    try:
        obs, _ = env.reset_scenario()
        total, steps, outcome = 0.0, 0, ""
        while not outcome:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += reward
            steps += 1
            if terminated or truncated:
                outcome = info["outcome"]
        onset = env.actor.onset_time if env.actor is not None else None
        actor_id = env.actor.id if env.actor is not None else None
        return ScenarioResult(spec, outcome, total, steps, env.takeover, onset, env.record, actor_id)
    finally:
        if own:
            env.close()


def _env_config(spec: ScenarioSpec, env_overrides: dict[str, Any] | None) -> TrafficEnvConfig:
    """The policy's env settings plus the scenario's, on the scenario's route."""
    overrides = {**(env_overrides or {}), **spec.env, "ego_routes": [spec.ego_route]}
    return TrafficEnvConfig.from_overrides(spec.net, overrides)


def driver_config(spec: ScenarioSpec) -> DriverConfig:
    """The spec's pseudo-driver settings (a bad field raises ConfigError naming it)."""
    unknown = set(spec.driver) - set(DriverConfig.__dataclass_fields__)
    if unknown:
        raise ConfigError(f"{spec.family}: unknown [driver] fields {sorted(unknown)}")
    return DriverConfig(**spec.driver)


def reason_objects(result: ScenarioResult) -> tuple[ReasonObject, ...]:
    """The ground truth of a run: the abnormal actor and its onset (none for mild variants)."""
    spec = result.spec
    if spec.mild or spec.actor not in ("rush", "overtake") or result.onset_time is None:
        return ()
    assert result.actor_id is not None
    return (ReasonObject(id=result.actor_id, onset_time=round(float(result.onset_time), 6)),)


def accept(result: ScenarioResult) -> bool:
    """Whether a generation run gave a case of its family.

    Abnormal families need a policy-failure takeover after the onset; casual and non_policy need
    their own takeover kind (a policy failure there is not what the family is about); mild
    variants keep every run (they are test scenarios, disengaged at the end).
    """
    spec, tk = result.spec, result.takeover
    if result.record is None:
        return False
    if spec.mild:
        return spec.actor not in ("rush", "overtake") or result.onset_time is not None
    if tk is None:
        return False
    if spec.actor in ("rush", "overtake"):
        # the takeover must be for the actor, after its onset (else the case is about something else)
        reasons = reason_objects(result)
        return (
            tk.kind == "policy_failure"
            and bool(reasons)
            and tk.object_id == reasons[0].id
            and tk.time_s - spec.record_s < reasons[0].onset_time <= tk.time_s  # inside the case
        )
    if spec.actor == "debris":
        return tk.kind == "non_policy"
    return tk.kind == "casual"


def case_of(result: ScenarioResult, vehicle_id: str) -> tuple[Case, CaseLabel]:
    """The case (the last ``record_s`` seconds up to the disengagement and the
    :data:`POST_TAKEOVER_S` after it) and its label."""
    rec, spec = result.record, result.spec
    if rec is None:
        raise ConfigError(f"scenario {spec.case_id} has no recording")
    recorder = rec.recorder
    t = np.asarray(recorder.t)
    if spec.mild:
        # a test scenario: the recording ends (disengaged) at its end, or early enough to hold the
        # mild manoeuvre
        d = (
            float(t[-1])
            if result.onset_time is None
            else min(float(t[-1]), result.onset_time + 0.5 * spec.record_s)
        )
    else:
        d = result.takeover.time_s if result.takeover is not None else float(t[-1])
    full = recorder.to_case(
        case_id=spec.case_id,
        vehicle_id=vehicle_id,
        net=spec.net,
        dt=rec.dt,
        ego_route=rec.route,
        disengagement_time=min(max(d, float(t[0])), float(t[-1])),
        source="generated",  # not the family: that would tell the reasoning the answer
        ego_size_m=(float(rec.ego.length_m), float(rec.ego.width_m)),
        created_at=GENERATED_AT,
    )
    k_end = full.frame_index(full.disengagement_time) + 1
    k0 = max(0, k_end - round(spec.record_s / rec.dt))
    k_stop = k_end + round(POST_TAKEOVER_S / rec.dt)
    case = full.window(k0, k_stop).validate()
    reasons = reason_objects(result)
    case_ids = set(case.objects.ids)
    d = case.disengagement_time
    reasons = tuple(r for r in reasons if r.id in case_ids and case.t[0] <= r.onset_time <= d)
    label = CaseLabel(case.case_id, spec.family, "", reasons)
    return case, label


def with_file(label: CaseLabel, file: str) -> CaseLabel:
    """The label pointing at its case file."""
    return replace(label, file=file)
