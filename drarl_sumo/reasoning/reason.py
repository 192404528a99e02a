"""Disengagement reasoning: trace back from ``d`` to each object's first OOD state (paper §IV-D).

For every object ``i`` and every reasoning frame ``t`` (every 0.5 s, aligned on the
disengagement frame ``d``) whose real position ``gamma`` frames later is in the log, the
predictor trained on the policy's history draws ``S`` positions at ``t + gamma``
(:func:`~drarl_sumo.reasoning.cvae.sample_future`), and
:func:`~drarl_sumo.reasoning.ood.tail_probability` scores the real one: ``e``. A pair with
``e < e_o`` is an out-of-distribution state. Tracing back from ``d`` to the start of the log,
an object's reason start ``b`` is the time of its first OOD state; the reason is
``R = {q_i^{b:d}}`` over the flagged objects. No flagged object: a *casual* disengagement
(or a non-policy one: the cause is nothing the policy could have seen move).

Radius filter (optional, the paper's R = 20 m): only pairs whose object is within
``radius_m`` of the ego at ``t`` (box centres) are tested, since only nearby objects can
cause a disengagement.

All pairs of a case go through the predictor and the KDE test in a few batched calls; the
random draws are seeded, so a case always gets the same reason.

The result as data (:class:`~drarl_sumo.reasons.ObjectReason`, the JSON record
:class:`~drarl_sumo.reasons.ReasonRecord`, :data:`~drarl_sumo.reasons.VERDICTS`) lives in
:mod:`drarl_sumo.reasons`, which readers of reasons import without torch; ``ObjectReason`` and
``VERDICTS`` are re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drarl_sumo.cases import Case
from drarl_sumo.errors import ConfigError
from drarl_sumo.progress import bar_disable
from drarl_sumo.reasoning.cvae import TrajectoryCVAE, batch_from_samples, sample_paths
from drarl_sumo.reasoning.features import KINDS, case_features, points_to_world
from drarl_sumo.reasoning.ood import DEFAULT_N_DRAWS, MIN_KERNEL_VAR_M2, REASON_E_O, tail_probability
from drarl_sumo.reasons import VERDICTS, ObjectReason, ReasonRecord  # the result as data (no torch)

PAPER_RADIUS_M = 20.0


@dataclass(frozen=True)
class ReasonConfig:
    """Settings of the reasoning.

    Attributes:
        samples: ``S``, predicted positions per (object, frame) pair (paper: 1000).
        e_o: OOD threshold on ``e`` (paper: 1e-4; default :data:`REASON_E_O`, 1e-3).
        radius_m: test only objects within this distance of the ego [m]; None tests all.
        n_draws: importance-sampling draws of the tail probability per pair.
        seed: seed of the predictor's and the KDE test's random draws.
        chunk: pairs per predictor forward pass (bounds memory: ``chunk * samples`` paths).
        min_kernel_std_m: smallest standard deviation of the KDE's kernel [m]: the position
            resolution of the test (a prediction sharper than this is widened to it).
        vehicle_min_kernel_std_m: the same for vehicles; None: ``min_kernel_std_m``. SUMO
            drives cars so smoothly that the predictor learns centimetre-wide futures, and a
            normal, gentle change of speed then lies far in its tail. Cyclists keep the
            general floor: a rushing cyclist is a reason the test must resolve.
        short_horizon: also test the frames whose ``t + gamma`` lies beyond the log (the last
            second before ``d``, as a log ends at the takeover), at the furthest prediction
            step that is logged (0.5 s). False is the paper's test (``gamma`` only).
        persistence: consecutive OOD frames that make an object a reason (see
            :func:`trace_back`; 1 is the paper's rule).
        reaction_radius_m: a flagged object whose abnormal motion starts after another
            flagged object's, within this distance of it [m], is reported as a reaction to it
            (:func:`split_reactions`), not as a reason; None keeps every flagged object a
            reason (the paper).
        calibrated: replace ``e`` by its p-value among held-out normal pairs of the same kind
            and prediction step when the predictor has a tail calibration
            (:mod:`~drarl_sumo.reasoning.tail`; ``calibration.json`` next to ``predictor.pt``),
            so ``e_o`` is the per-pair false-alarm rate. Off by default (the predictor's raw
            ``e``): on the tuning sets it meets the casual targets but loses the rushers
            (README "The operating curve with the calibrated tail").
    """

    samples: int = 1000
    e_o: float = REASON_E_O
    radius_m: float | None = PAPER_RADIUS_M
    n_draws: int = DEFAULT_N_DRAWS
    seed: int = 0
    chunk: int = 256
    min_kernel_std_m: float = math.sqrt(MIN_KERNEL_VAR_M2)
    vehicle_min_kernel_std_m: float | None = 0.1
    short_horizon: bool = True
    persistence: int = 2
    reaction_radius_m: float | None = 20.0
    calibrated: bool = False

    def __post_init__(self) -> None:
        for name, minimum in (("samples", 2), ("n_draws", 8), ("chunk", 1), ("seed", 0), ("persistence", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ConfigError(f"ReasonConfig.{name} = {value!r} (must be an integer >= {minimum})")
        if not (isinstance(self.e_o, (int, float)) and 0.0 < self.e_o < 1.0):
            raise ConfigError(f"ReasonConfig.e_o = {self.e_o!r} (must be in (0, 1))")
        for name in ("min_kernel_std_m", "vehicle_min_kernel_std_m"):
            value = getattr(self, name)
            if value is None and name != "min_kernel_std_m":
                continue
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 < value < 100):
                raise ConfigError(f"ReasonConfig.{name} = {value!r} (must be in (0, 100) m)")
        for name in ("radius_m", "reaction_radius_m"):
            value = getattr(self, name)
            if value is not None and not (
                isinstance(value, (int, float))
                and not isinstance(value, bool)
                and math.isfinite(value)
                and value > 0
            ):
                raise ConfigError(f"ReasonConfig.{name} = {value!r} (must be > 0, or None for no filter)")

    def test_settings(self) -> dict[str, Any]:
        """The settings ``e`` depends on (a tail calibration must have been fitted with them)."""
        vehicle = self.vehicle_min_kernel_std_m
        return {
            "samples": self.samples,
            "n_draws": self.n_draws,
            "min_kernel_std_m": float(self.min_kernel_std_m),
            "vehicle_min_kernel_std_m": None if vehicle is None else float(vehicle),
        }

    def kernel_floor_m(self, kind_index: np.ndarray) -> np.ndarray:
        """The smallest kernel standard deviation [m] of each pair, by its kind (:data:`KINDS`)."""
        floor = np.full(np.shape(kind_index), float(self.min_kernel_std_m))
        if self.vehicle_min_kernel_std_m is not None:
            floor[np.asarray(kind_index) == KINDS.index("vehicle")] = self.vehicle_min_kernel_std_m
        return floor


@dataclass(frozen=True, eq=False)
class PairScores:
    """Every tested (object, frame) pair of a case, for plots and calibration.

    Attributes:
        object_row: (P,) object row in the case; ``time``: (P,) time of ``t`` [s];
        e: (P,) the OOD scores; ``distance_m``: (P,) distance to the ego at ``t``;
        real: (P, 2) real world position at ``t + gamma``; ``origin``: (P, 2) world position
        at ``t``; ``samples``: (P, S, 2) predicted world positions at ``t + gamma`` (only
        when kept, else None); ``horizon_steps``: (P,) the prediction step tested (``gamma``,
        or fewer for the last frames before ``d`` with ``short_horizon``); ``e_raw``: (P,) the
        predictor's own scores when ``e`` is calibrated (:func:`calibrated_scores`), else None.
    """

    object_row: np.ndarray
    time: np.ndarray
    e: np.ndarray
    distance_m: np.ndarray
    real: np.ndarray
    origin: np.ndarray
    samples: np.ndarray | None = None
    horizon_steps: np.ndarray | None = None
    e_raw: np.ndarray | None = None

    def raw(self) -> PairScores:
        """The same pairs with the predictor's own scores (itself when ``e`` is not calibrated)."""
        return self if self.e_raw is None else dataclasses.replace(self, e=self.e_raw, e_raw=None)


@dataclass(frozen=True, eq=False)
class Reason:
    """The reasoning result of one case.

    Attributes:
        case_id: the case's id; ``file``: where it was read from ("" when given in memory).
        verdict: ``"policy_failure"`` (some object flagged) or ``"casual"``.
        objects: the flagged objects (the reasons), earliest ``b_time`` first.
        reactions: flagged objects that reacted to an earlier one (not reasons).
        d_time: the disengagement time [s].
        pairs_tested: number of (object, frame) pairs scored.
        config: the settings used.
        scores: every scored pair (for plots and calibration).
    """

    case_id: str
    file: str
    verdict: str
    objects: tuple[ObjectReason, ...]
    d_time: float
    pairs_tested: int
    config: ReasonConfig
    scores: PairScores = field(repr=False)
    reactions: tuple[ObjectReason, ...] = ()

    def record(self) -> ReasonRecord:
        """The result as data (:class:`~drarl_sumo.reasons.ReasonRecord`, readable without torch)."""
        return ReasonRecord(
            case_id=self.case_id,
            file=self.file,
            verdict=self.verdict,
            d_time=self.d_time,
            objects=self.objects,
            reactions=self.reactions,
        )

    def to_json(self) -> dict[str, Any]:
        """One line of ``drarl reason --json`` (:meth:`ReasonRecord.to_json`)."""
        return self.record().to_json()


def _pair_distance(case: Case, feats: dict[str, np.ndarray]) -> np.ndarray:
    frame = feats["frame"]
    ego = np.stack([case.ego.x[frame], case.ego.y[frame]], axis=-1)
    return np.hypot(*(feats["origin"] - ego).T)


def score_pairs(
    case: Case, model: TrajectoryCVAE, config: ReasonConfig | None = None, *, keep_samples: bool = False
) -> PairScores:
    """``e`` of every testable (object, frame) pair of a case (radius filter applied).

    A pair is testable when the object has the predictor's required past at ``t`` and is
    logged at ``t + gamma``; with ``radius_m`` it must also be within that distance of the
    ego at ``t``.
    """
    config = ReasonConfig() if config is None else config
    feats = case_features(case, model.features)
    dist = _pair_distance(case, feats) if feats["object"].size else np.zeros(0)
    step, target = _horizons(case, feats, model.config.gamma, model.features.frame_step, config)
    keep = step > 0
    if config.radius_m is not None:
        keep &= dist <= config.radius_m
    idx = np.nonzero(keep)[0]
    feats = {k: v[idx] for k, v in feats.items()}
    step, target = step[idx], target[idx]
    raw, samples = score_samples(model, feats, step, target, config, keep_samples=keep_samples)
    e = calibrated_scores(model, config, raw, feats["kind_index"], step)
    real = points_to_world(target[:, None, :], feats["origin"], feats["frame_yaw"])[:, 0]
    return PairScores(
        object_row=feats["object"],
        time=feats["time"],
        e=e,
        distance_m=dist[idx],
        real=real,
        origin=np.asarray(feats["origin"], dtype=np.float64),
        samples=samples,
        horizon_steps=step,
        e_raw=None if e is raw else raw,
    )


def score_samples(
    model: TrajectoryCVAE,
    feats: dict[str, np.ndarray],
    step: np.ndarray,
    target: np.ndarray,
    config: ReasonConfig,
    *,
    keep_samples: bool = False,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """``e`` of P samples, in chunks: ``config.samples`` predicted positions at prediction
    step ``step`` (P,) (1 .. gamma) against the real local displacements ``target`` (P, 2).

    Returns:
        ``e`` (P,) and, with ``keep_samples``, the predicted world positions (P, S, 2).
    """
    from tqdm import tqdm

    P = step.size
    e = np.zeros(P)
    kept: list[np.ndarray] = []
    gen = torch.Generator().manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    for lo in tqdm(range(0, P, config.chunk), desc="pairs", unit="chunk", disable=bar_disable(progress)):
        part = {k: v[lo : lo + config.chunk] for k, v in feats.items()}
        paths = sample_paths(model, batch_from_samples(part), config.samples, gen)  # (b, S, G, 2)
        b = paths.shape[0]
        pick = torch.from_numpy(step[lo : lo + b] - 1)[:, None, None, None].expand(-1, paths.shape[1], 1, 2)
        local = torch.gather(paths, 2, pick)[:, :, 0].double().numpy()  # (b, S, 2)
        e[lo : lo + b] = tail_probability(
            local,
            target[lo : lo + b],
            rng=rng,
            n_draws=config.n_draws,
            min_kernel_var_m2=config.kernel_floor_m(part["kind_index"]) ** 2,
        )
        if keep_samples:
            kept.append(points_to_world(local, part["origin"], part["frame_yaw"]).astype(np.float32))
    if not keep_samples:
        return e, None
    return e, np.concatenate(kept) if kept else np.zeros((0, config.samples, 2), np.float32)


def check_calibration(model: TrajectoryCVAE, config: ReasonConfig) -> None:
    """With ``config.calibrated``: the predictor has a tail calibration, fitted with these test
    settings (:meth:`ReasonConfig.test_settings`); never raw scores in silence.

    Raises:
        ConfigError: no calibration, or one fitted with other settings.
    """
    if not config.calibrated:
        return
    if model.calibration is None:
        raise ConfigError(
            "calibrated scores asked for, but the predictor has no tail calibration (calibration.json "
            "next to it; `drarl predictor calibrate --fit` makes one)"
        )
    model.calibration.check_settings(config.test_settings())


def calibrated_scores(
    model: TrajectoryCVAE, config: ReasonConfig, e: np.ndarray, kind_index: np.ndarray, step: np.ndarray
) -> np.ndarray:
    """``e`` as the test compares it with ``e_o``: with ``config.calibrated`` the predictor's tail
    calibration applied (:func:`check_calibration`), else the raw scores."""
    if not config.calibrated:
        return e
    check_calibration(model, config)
    return model.calibration.apply(e, kind_index, step, KINDS)


def _horizons(
    case: Case, feats: dict[str, np.ndarray], gamma: int, frame_step: int, config: ReasonConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: the prediction step tested (0: none) and the real displacement there.

    ``gamma`` where the log holds the object at ``t + gamma``; with ``short_horizon`` the
    furthest earlier step otherwise (the last second before ``d``, where the log ends).
    """
    S = feats["object"].size
    step = np.where(feats["target_valid"], gamma, 0).astype(np.int64)
    target = np.where(feats["target_valid"][:, None], feats["target"], 0.0).astype(np.float64)
    if not config.short_horizon or S == 0:
        return step, target
    obj, T = case.objects, case.num_frames
    c, s_ = np.cos(feats["frame_yaw"]), np.sin(feats["frame_yaw"])
    for k in range(gamma - 1, 0, -1):
        f = feats["frame"] + k * frame_step
        inside = f < T
        fc = np.minimum(f, T - 1)
        ok = (step == 0) & inside & obj.valid[feats["object"], fc]
        if not ok.any():
            continue
        dx = obj.x[feats["object"], fc] - feats["origin"][:, 0]
        dy = obj.y[feats["object"], fc] - feats["origin"][:, 1]
        local = np.stack([c * dx + s_ * dy, -s_ * dx + c * dy], axis=-1)
        target = np.where(ok[:, None], local, target)
        step = np.where(ok, k, step)
    return step, target


def trace_back(case: Case, scores: PairScores, e_o: float, persistence: int = 1) -> tuple[ObjectReason, ...]:
    """The flagged objects of a case, traced back from ``d`` over each object's tested frames.

    ``persistence = 1`` is the paper's rule: an object with any OOD frame at or before ``d`` is
    flagged and ``b`` is its first OOD frame. With ``persistence = n > 1`` an object is flagged
    only by a run of ``n`` consecutive OOD frames, or a shorter run that reaches its last
    tested frame (the log ends before it could go on); ``b`` is the start of the first such
    run. A single OOD frame the object then leaves (it returned to the distribution) is no
    reason. Frames after ``d`` (a log that runs on past the takeover) are not part of it.
    """
    d = case.disengagement_time
    out = []
    in_window = scores.time <= d + 1e-6
    for row in np.unique(scores.object_row[in_window]):
        mine = np.nonzero(in_window & (scores.object_row == row))[0]
        mine = mine[np.argsort(scores.time[mine], kind="stable")]
        ood = scores.e[mine] < e_o
        start = _first_run(ood, persistence)
        if start is None:
            continue
        first = mine[start]
        out.append(
            ObjectReason(
                id=case.objects.ids[row],
                kind=case.objects.kinds[row],
                b_time=float(scores.time[first]),
                d_time=float(d),
                min_e=float(scores.e[mine].min()),
                distance_m=float(scores.distance_m[first]),
                ood_times=tuple(float(t) for t in scores.time[mine[ood]]),
            )
        )
    return tuple(sorted(out, key=lambda o: (o.b_time, o.id)))


def split_reactions(
    case: Case, flagged: tuple[ObjectReason, ...], radius_m: float | None
) -> tuple[tuple[ObjectReason, ...], tuple[ObjectReason, ...]]:
    """``(reasons, reactions)``: which flagged objects caused the situation, which reacted to it.

    Beyond the paper. An abnormal object makes others behave abnormally too: a car that cuts in
    makes the car behind brake hard, a pedestrian on the road makes a cyclist swerve. Their own
    OOD onsets come later, near the cause. So, in order of ``b_time``: an object whose ``b`` is
    later than an already flagged object's and that is within ``radius_m`` of it at its own
    ``b`` is a reaction to the nearest such object; every other flagged object is a reason.
    Objects with the same ``b`` are all reasons. ``radius_m = None`` keeps them all reasons.
    """
    if radius_m is None or len(flagged) < 2:
        return tuple(flagged), ()
    row = {oid: k for k, oid in enumerate(case.objects.ids)}
    obj = case.objects

    def where(oid: str, frame: int) -> np.ndarray | None:
        r = row[oid]
        seen = np.nonzero(obj.valid[r, : frame + 1])[0]
        if seen.size == 0:
            return None
        k = seen[-1]  # its position then, or where it was last seen
        return np.array([obj.x[r, k], obj.y[r, k]])

    reasons: list[ObjectReason] = []
    reactions: list[ObjectReason] = []
    earlier: list[ObjectReason] = []
    for o in sorted(flagged, key=lambda o: (o.b_time, o.id)):
        frame = case.frame_index(o.b_time)
        here = where(o.id, frame)
        best, best_d = None, math.inf
        for p in earlier:
            if p.b_time >= o.b_time - 1e-6:
                continue
            there = where(p.id, frame)
            if here is None or there is None:
                continue
            dist = float(np.hypot(*(here - there)))
            if dist <= radius_m and dist < best_d:
                best, best_d = p, dist
        if best is None:
            reasons.append(o)
        else:
            reactions.append(dataclasses.replace(o, reaction_to=best.id))
        earlier.append(o)
    return tuple(reasons), tuple(reactions)


def _first_run(ood: np.ndarray, persistence: int) -> int | None:
    """Index where the first run of ``persistence`` True values (or one reaching the end) starts."""
    run = 0
    for i, flag in enumerate(ood.tolist()):
        run = run + 1 if flag else 0
        if run >= persistence or (flag and i == ood.size - 1):
            return i - run + 1
    return None


def filter_radius(scores: PairScores, radius_m: float | None) -> PairScores:
    """The pairs of ``scores`` within ``radius_m`` of the ego (all for None)."""
    if radius_m is None:
        return scores
    keep = scores.distance_m <= radius_m
    return PairScores(
        object_row=scores.object_row[keep],
        time=scores.time[keep],
        e=scores.e[keep],
        distance_m=scores.distance_m[keep],
        real=scores.real[keep],
        origin=scores.origin[keep],
        samples=None if scores.samples is None else scores.samples[keep],
        horizon_steps=None if scores.horizon_steps is None else scores.horizon_steps[keep],
        e_raw=None if scores.e_raw is None else scores.e_raw[keep],
    )


def reason_case(
    case: Case,
    model: TrajectoryCVAE,
    config: ReasonConfig | None = None,
    *,
    file: str | Path = "",
    keep_samples: bool = False,
) -> Reason:
    """The reason of one disengagement case (see the module docstring)."""
    config = ReasonConfig() if config is None else config
    if model.features is None:
        raise ConfigError("the predictor has no feature settings (train it with `drarl predictor fit`)")
    if case.num_frames > case.disengagement_frame + 1:
        # frames after the takeover (the driver's): the reasoning looks up to the takeover only
        case = case.window(0, case.disengagement_frame + 1)
    scores = score_pairs(case, model, config, keep_samples=keep_samples)
    flagged = trace_back(case, scores, config.e_o, config.persistence)
    objects, reactions = split_reactions(case, flagged, config.reaction_radius_m)
    return Reason(
        case_id=case.case_id,
        file=str(file),
        verdict=VERDICTS[0] if objects else VERDICTS[1],
        objects=objects,
        d_time=case.disengagement_time,
        pairs_tested=int(scores.e.size),
        config=config,
        scores=scores,
        reactions=reactions,
    )


def reason_files(
    paths: Sequence[str | Path],
    model: TrajectoryCVAE,
    config: ReasonConfig | None = None,
    *,
    limits=None,
    keep_samples: bool = False,
) -> Iterator[tuple[Path, Reason | Exception, Case | None]]:
    """Reason many case files with one loaded predictor; a bad file yields its error, not a stop.

    Yields:
        ``(path, reason, case)``, or ``(path, error, None)`` for a file that cannot be read
        (a :class:`~drarl_sumo.errors.DrarlError` or ``OSError``).
    """
    from drarl_sumo.errors import DrarlError
    from drarl_sumo.mcap_io import read_case

    for p in paths:
        path = Path(p)
        try:
            case = read_case(path) if limits is None else read_case(path, limits=limits)
        except (DrarlError, OSError) as exc:
            yield path, exc, None
            continue
        yield path, reason_case(case, model, config, file=path, keep_samples=keep_samples), case
