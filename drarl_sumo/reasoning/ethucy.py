"""The predictor on the ETH/UCY pedestrian benchmark (leave-one-scene-out, 8 observed + 12 predicted).

A sanity check of :mod:`drarl_sumo.reasoning.cvae` against published numbers: the same feature
code (:func:`~drarl_sumo.reasoning.features.sample_features`) and the same CVAE, trained on the
train/val files of four scenes and scored on the fifth, as in Trajectron++ (Salzmann et al.
2020) and Social GAN, whose splits these are (``data/ethucy/README.md``).

**Files.** ``raw/<scene>/<split>/<file>.txt``, tab-separated ``frame_id track_id x y`` (x, y in
metres, world frame). Frame ids step by 10 (every 10th video frame at 25 fps): native frame
``k`` of a file is ``frame_id = first + 10 k``, ``dt = 0.4`` s. ``<scene>/train`` and
``<scene>/val`` already hold the *other* scenes' files; ``<scene>/test`` is the held-out scene.
Each file is one recording (:class:`Recording`, :func:`read_recording`).

**Tracks.** A file becomes a :class:`~drarl_sumo.reasoning.features.TrackView` without an ego
(``ego=None``: every neighbour slot goes to other pedestrians) by
:func:`track_view_from_recording`. The files hold positions only; velocities are *backward*
differences ``v_k = (p_k - p_{k-1}) / dt``, so a pedestrian counts as present at frame ``k``
only where it is also annotated at ``k - 1`` (the first annotated frame of a track gives a
position but no state). Heading is the direction of that velocity, held while the pedestrian
moves slower than :data:`HEADING_MIN_SPEED_MPS`. Everything at frame ``k`` depends on
annotations at ``k`` and ``k - 1`` only: no future leak (Trajectron++'s published numbers use
central differences, ``v_k = (p_{k+1} - p_{k-1}) / 2 dt``, which put the first future position
into the observation; its issues #26, #40, #53).

**Samples** (:func:`samples_from_recording`, :data:`ETHUCY_FEATURES`): frame step 1 (0.4 s),
``c = 7`` past rows (rows ``t - 7 .. t``), ``gamma = 12``, pedestrians only, neighbours within
3 m (Trajectron++'s ped-ped attention radius). The protocol's "8 observed positions" ``t - 7 ..
t`` give 7 backward velocities, so a sample needs its object present in 7 of the 8 rows
(``min_past_frames = 7``); the oldest row is filled when the track holds one more frame. Every
frame with enough past is a sample (``require_target=False``): the ones whose object is still
there 12 frames later are scored, the others only serve to find the intermediate future steps
(:func:`~drarl_sumo.reasoning.cvae.future_from_samples`, which matches samples by ``episode``,
``worker``, ``object``: each file gets its own ``episode``). For the same reason a training
subsample (:func:`draw_targets`) keeps every sample and forgets the targets of those not drawn:
the CVAE then trains on the drawn ones only, still with all 12 steps known.

**Metrics** (:func:`run_ethucy`): ADE over the 12 future steps and FDE at the 12th, best of 20
samples and most likely (``argmax p(z|x)``, mean controls), in metres, per held-out scene and
their mean, next to Trajectron++'s published rows (:data:`TRAJECTRON_PUBLISHED`, with the leak)
and a re-run without it (:data:`TRAJECTRON_NO_LEAK`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drarl_sumo.cases import ObjectTracks
from drarl_sumo.errors import CaseFormatError, ConfigError
from drarl_sumo.progress import bar_disable
from drarl_sumo.reasoning.features import FeatureConfig, TrackView, sample_features

if TYPE_CHECKING:  # torch is imported only when a predictor is trained
    from drarl_sumo.reasoning.cvae import CVAEConfig

#: The five held-out scenes, in the usual table order.
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
#: Native frame step of the files [s] (2.5 Hz).
DT_S = 0.4
#: Frame-id increment of one native frame (every 10th video frame is annotated).
FRAME_ID_STEP = 10
#: Observed positions (the current one included) and predicted steps of the protocol.
OBSERVED_FRAMES, PREDICTED_FRAMES = 8, 12
#: Below this speed a pedestrian keeps its last heading [m/s] (annotation noise is ~1 cm/frame).
HEADING_MIN_SPEED_MPS = 0.1
#: Largest tracks x frames grid a file may span (the largest benchmark file spans 0.3 M).
MAX_GRID_CELLS = 50_000_000
#: Footprint given to every pedestrian (the features do not use it) [m].
PEDESTRIAN_SIZE_M = 0.5
#: Trajectron++ as published (Salzmann et al., ECCV 2020), best-of-20 ADE / FDE [m]: with the leak.
TRAJECTRON_PUBLISHED = {
    "eth": (0.39, 0.83),
    "hotel": (0.12, 0.21),
    "univ": (0.20, 0.44),
    "zara1": (0.15, 0.33),
    "zara2": (0.11, 0.25),
}
#: Trajectron++ re-run after the velocity fix (approximate), best-of-20 ADE / FDE [m].
TRAJECTRON_NO_LEAK = {
    "eth": (0.67, 1.18),
    "hotel": (0.18, 0.28),
    "univ": (0.30, 0.54),
    "zara1": (0.25, 0.41),
    "zara2": (0.18, 0.32),
}
#: Feature settings of the benchmark (the CVAE needs ``gamma = 12``, ``frame_s = 0.4``).
ETHUCY_FEATURES = FeatureConfig(
    dt=DT_S,
    frame_step=1,
    past_frames=OBSERVED_FRAMES - 1,
    gamma=PREDICTED_FRAMES,
    neighbour_radius_m=3.0,
    min_past_frames=OBSERVED_FRAMES - 1,
    kinds=("pedestrian",),
)
#: Defaults of :func:`run_ethucy`: all training samples (10k-30k scored per fold), 15 epochs: the
#: five folds take about an hour on one thread (one epoch of the eth fold: 48 s).
DEFAULT_EPOCHS = 15
DEFAULT_MAX_TRAIN_SAMPLES: int | None = None


# ================================================================================ recordings


@dataclass(frozen=True, eq=False)
class Recording:
    """One ETH/UCY file as tracks on its frame grid.

    Attributes:
        name: where it comes from (``"eth/test/biwi_eth.txt"``), for messages and reports.
        frame_ids: (T,) int64 frame id of every native frame, ``first + 10 k``.
        track_ids: (N,) int64 track ids, increasing.
        x, y: (N, T) float64 positions [m], NaN where the track is not annotated.
        valid: (N, T) bool, annotated.
    """

    name: str
    frame_ids: np.ndarray
    track_ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    valid: np.ndarray

    @property
    def num_frames(self) -> int:
        """T, native frames from the first to the last annotated one."""
        return int(self.frame_ids.shape[0])

    @property
    def num_tracks(self) -> int:
        """N, distinct track ids."""
        return int(self.track_ids.shape[0])


def _integral(value: float, what: str, where: str) -> int:
    if not value.is_integer():
        raise CaseFormatError(f"{where}: {what} = {value!r} (expected an integer)")
    return int(value)


def read_recording(
    path: Path | str, *, name: str | None = None, frame_id_step: int = FRAME_ID_STEP
) -> Recording:
    """Read one raw ETH/UCY file (``frame_id track_id x y`` per line, tab- or space-separated).

    Blank lines are skipped. Frame ids need not be sorted but must lie on one grid of step
    ``frame_id_step``; frames without any annotation inside the span are kept (as frames where
    nobody is present), so time stays real.

    Args:
        path: the file.
        name: its name in messages and reports (default: the path).
        frame_id_step: frame-id increment of one native frame.

    Returns:
        The recording.

    Raises:
        FileNotFoundError: no such file.
        CaseFormatError: a bad line (the message names the file and the line: wrong field
            count, not a number, not finite, a non-integer id, a frame id off the grid, a track
            annotated twice in one frame), no data at all, or a span of more than
            :data:`MAX_GRID_CELLS` track-frames.
    """
    path = Path(path)
    name = str(path) if name is None else name
    rows: list[tuple[int, int, float, float]] = []
    where_of: list[int] = []
    with path.open(encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            fields = line.split()
            if not fields:
                continue
            where = f"{name}:{lineno}"
            if len(fields) != 4:
                raise CaseFormatError(
                    f"{where}: {len(fields)} fields in {line.strip()!r} (expected 4: frame_id track_id x y)"
                )
            try:
                values = [float(f) for f in fields]
            except ValueError:
                raise CaseFormatError(f"{where}: not a number in {line.strip()!r}") from None
            bad = [
                f
                for f, v in zip(("frame_id", "track_id", "x", "y"), values, strict=True)
                if not math.isfinite(v)
            ]
            if bad:
                raise CaseFormatError(f"{where}: {bad[0]} is not finite in {line.strip()!r}")
            frame = _integral(values[0], "frame_id", where)
            track = _integral(values[1], "track_id", where)
            rows.append((frame, track, values[2], values[3]))
            where_of.append(lineno)
    if not rows:
        raise CaseFormatError(f"{name}: no data (expected lines of frame_id track_id x y)")
    frames = np.array([r[0] for r in rows], dtype=np.int64)
    tracks = np.array([r[1] for r in rows], dtype=np.int64)
    xy = np.array([(r[2], r[3]) for r in rows], dtype=np.float64)
    first = int(frames.min())
    off_grid = np.nonzero((frames - first) % frame_id_step)[0]
    if off_grid.size:
        i = int(off_grid[0])
        raise CaseFormatError(
            f"{name}:{where_of[i]}: frame_id = {int(frames[i])} is off the grid {first} + "
            f"{frame_id_step} k of this file"
        )
    col = (frames - first) // frame_id_step
    track_ids, row = np.unique(tracks, return_inverse=True)
    T, N = int(col.max()) + 1, track_ids.size
    if T * N > MAX_GRID_CELLS:
        raise CaseFormatError(
            f"{name}: {N} tracks over {T} frames (frame ids {first} .. {int(frames.max())}) exceed "
            f"{MAX_GRID_CELLS} cells"
        )
    key = row * T + col
    order = np.argsort(key, kind="stable")
    dup = np.nonzero(np.diff(key[order]) == 0)[0]
    if dup.size:
        a, b = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
        raise CaseFormatError(
            f"{name}:{where_of[b]}: track {int(tracks[b])} at frame {int(frames[b])} is annotated "
            f"twice (also on line {where_of[a]})"
        )
    x = np.full((N, T), np.nan)
    y = np.full((N, T), np.nan)
    valid = np.zeros((N, T), dtype=bool)
    x[row, col], y[row, col], valid[row, col] = xy[:, 0], xy[:, 1], True
    return Recording(name, first + frame_id_step * np.arange(T, dtype=np.int64), track_ids, x, y, valid)


def track_view_from_recording(rec: Recording, dt: float = DT_S) -> TrackView:
    """The recording as ego-less tracks of pedestrians, states from backward differences.

    A pedestrian is present at frame ``k`` where it is annotated at ``k`` and ``k - 1``:
    ``v_k = (p_k - p_{k-1}) / dt``; heading ``atan2(v_y, v_x)``, held from the previous frame
    while the speed is below :data:`HEADING_MIN_SPEED_MPS` (0 before the track first moves).

    Args:
        rec: the recording.
        dt: native frame step [s].

    Returns:
        A :class:`TrackView` with ``ego=None``; object ids are the track ids as strings.
    """
    T = rec.num_frames
    present = rec.valid.copy()
    present[:, 0] = False
    present[:, 1:] &= rec.valid[:, :-1]
    vx = np.zeros_like(rec.x)
    vy = np.zeros_like(rec.y)
    vx[:, 1:] = (rec.x[:, 1:] - rec.x[:, :-1]) / dt
    vy[:, 1:] = (rec.y[:, 1:] - rec.y[:, :-1]) / dt
    vx, vy = np.where(present, vx, 0.0), np.where(present, vy, 0.0)
    moving = present & (np.hypot(vx, vy) >= HEADING_MIN_SPEED_MPS)
    heading = np.arctan2(vy, vx)
    yaw = np.zeros_like(rec.x)
    last = np.zeros(rec.num_tracks)
    for k in range(T):  # causal hold: the heading at k only uses frames <= k
        last = np.where(moving[:, k], heading[:, k], np.where(present[:, k], last, 0.0))
        yaw[:, k] = last
    N = rec.num_tracks
    objects = ObjectTracks(
        ids=tuple(str(int(i)) for i in rec.track_ids),
        kinds=("pedestrian",) * N,
        x=rec.x,
        y=rec.y,
        yaw=yaw,
        vx=vx,
        vy=vy,
        length_m=np.full(N, PEDESTRIAN_SIZE_M),
        width_m=np.full(N, PEDESTRIAN_SIZE_M),
        valid=present,
    )
    return TrackView(rec.name, dt * np.arange(T), dt, None, objects)


# =================================================================================== samples


def samples_from_recording(
    rec: Recording, features: FeatureConfig = ETHUCY_FEATURES, *, episode: int = 0
) -> dict[str, np.ndarray]:
    """Every (pedestrian, frame) sample of one recording, scored or not.

    Args:
        rec: the recording.
        features: feature settings (``dt`` must be :data:`DT_S`).
        episode: the recording's key in ``"episode"`` (distinct per file of a data set, so the
            future steps of different files never mix).

    Returns:
        The arrays of :func:`~drarl_sumo.reasoning.features.sample_features`
        (``require_target=False``: ``target_valid`` marks the scored samples) plus
        ``"episode"`` (= ``episode``) and ``"worker"`` (0): (S,) int64.

    Raises:
        ConfigError: ``features.dt`` is not the files' 0.4 s.
    """
    out = sample_features(track_view_from_recording(rec, DT_S), features, require_target=False)
    S = out["object"].size
    out["episode"] = np.full(S, episode, dtype=np.int64)
    out["worker"] = np.zeros(S, dtype=np.int64)
    return out


def _join(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def load_split(
    folder: Path,
    features: FeatureConfig = ETHUCY_FEATURES,
    *,
    first_episode: int = 0,
    root: Path | None = None,
) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """The samples of every ``*.txt`` file of a folder, file ``i`` as episode ``first_episode + i``.

    Args:
        folder: e.g. ``raw/eth/train``.
        features: feature settings.
        first_episode: episode key of the first file (files in name order).
        root: names in reports are relative to this folder (default: the folder's parent's parent).

    Returns:
        The joined samples and, per file, ``{"file", "episode", "tracks", "frames", "samples",
        "scored"}``.

    Raises:
        ConfigError: the folder holds no ``*.txt`` file.
        CaseFormatError: a bad file.
    """
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise ConfigError(f"no *.txt files in {folder}")
    root = folder.parent.parent if root is None else root
    parts, sources = [], []
    for i, path in enumerate(files):
        name = str(path.relative_to(root)) if path.is_relative_to(root) else str(path)
        rec = read_recording(path, name=name)
        part = samples_from_recording(rec, features, episode=first_episode + i)
        parts.append(part)
        sources.append(
            {
                "file": name,
                "episode": first_episode + i,
                "tracks": rec.num_tracks,
                "frames": rec.num_frames,
                "samples": int(part["object"].size),
                "scored": int(part["target_valid"].sum()),
            }
        )
    return _join(parts), sources


def draw_targets(samples: dict[str, np.ndarray], n: int | None, seed: int) -> dict[str, np.ndarray]:
    """A training subsample of ``n`` scored samples that keeps the others as future look-ups.

    The samples not drawn lose their target (``target`` NaN, ``target_valid`` False), so the
    CVAE does not train on them, but their positions still give the drawn samples' 12 future
    steps (:func:`~drarl_sumo.reasoning.cvae.future_from_samples`). Dropping them instead
    would leave the drawn samples with the last step only.

    Args:
        samples: arrays with ``target`` and ``target_valid``.
        n: scored samples to keep (None, or at least as many as there are: all).
        seed: draw seed.

    Returns:
        The samples, with new ``target`` / ``target_valid`` arrays (the others shared).
    """
    scored = np.nonzero(samples["target_valid"])[0]
    if n is None or scored.size <= n:
        return samples
    keep = np.zeros(samples["target_valid"].shape, dtype=bool)
    keep[np.random.default_rng(seed).choice(scored, size=n, replace=False)] = True
    out = dict(samples)
    out["target_valid"] = keep
    out["target"] = np.where(keep[:, None], samples["target"], np.float32(np.nan)).astype(np.float32)
    return out


# ================================================================================ benchmark


def resolve_data_root(data_dir: Path | str) -> Path:
    """The folder that holds the scene folders: ``data_dir/raw`` if it exists, else ``data_dir``.

    Raises:
        ConfigError: neither holds the scene folders.
    """
    data_dir = Path(data_dir)
    for root in (data_dir / "raw", data_dir):
        if root.is_dir() and any((root / s).is_dir() for s in SCENES):
            return root
    raise ConfigError(
        f"ETH/UCY data {data_dir}: no scene folders ({', '.join(SCENES)}) in it or in its raw/ folder"
    )


def _check_scenes(scenes: Iterable[str]) -> tuple[str, ...]:
    scenes = (scenes,) if isinstance(scenes, str) else tuple(scenes)
    unknown = [s for s in scenes if s not in SCENES]
    if not scenes or unknown or len(set(scenes)) != len(scenes):
        raise ConfigError(
            f"scenes = {list(scenes)!r} (distinct scenes out of {', '.join(SCENES)}, at least one)"
        )
    return scenes


def _ours(metrics: dict[str, Any], best_of: int) -> dict[str, Any]:
    keys = (f"ade_best_of_{best_of}", f"fde_best_of_{best_of}", "ade_most_likely", "fde_most_likely")
    return {
        "samples": metrics["samples"],
        **{k: metrics[k] for k in keys},
        "fde_constant_velocity": metrics["fde_constant_velocity"],
    }


def _ade_fde(pair: tuple[float, float]) -> dict[str, float]:
    return {"ade": pair[0], "fde": pair[1]}


def _mean(values: list[float | None]) -> float | None:
    return None if not values or any(v is None for v in values) else float(np.mean(values))


def make_table(results: dict[str, dict[str, Any]], best_of: int, settings: dict[str, Any]) -> dict[str, Any]:
    """The benchmark table from the test metrics of each fold.

    Args:
        results: scene -> the :func:`~drarl_sumo.reasoning.cvae.evaluate` metrics of its test files.
        best_of: N of the best-of-N metrics.
        settings: what the run used (saved in the table).

    Returns:
        JSON-able: ``protocol``, ``settings`` and ``rows``: per scene (in :data:`SCENES` order)
        and ``"mean"`` (unweighted over the scenes, as in the papers), each with ``ours``
        (test ``samples``, ``ade_best_of_N``, ``fde_best_of_N``, ``ade_most_likely``,
        ``fde_most_likely``, ``fde_constant_velocity``), ``trajectron_published`` and
        ``trajectron_no_leak`` (``ade``, ``fde``).
    """
    scenes = [s for s in SCENES if s in results]
    rows: dict[str, Any] = {}
    for s in scenes:
        rows[s] = {
            "ours": _ours(results[s], best_of),
            "trajectron_published": _ade_fde(TRAJECTRON_PUBLISHED[s]),
            "trajectron_no_leak": _ade_fde(TRAJECTRON_NO_LEAK[s]),
        }
    if scenes:
        mean: dict[str, Any] = {"ours": {"samples": int(sum(rows[s]["ours"]["samples"] for s in scenes))}}
        for k in rows[scenes[0]]["ours"]:
            if k != "samples":
                mean["ours"][k] = _mean([rows[s]["ours"][k] for s in scenes])
        for ref in ("trajectron_published", "trajectron_no_leak"):
            mean[ref] = {m: _mean([rows[s][ref][m] for s in scenes]) for m in ("ade", "fde")}
        rows["mean"] = mean
    return {
        "protocol": {
            "observed_frames": OBSERVED_FRAMES,
            "predicted_frames": PREDICTED_FRAMES,
            "dt_s": DT_S,
            "best_of": best_of,
            "units": "m",
            "split": "leave-one-scene-out (Social GAN splits); test = <scene>/test",
        },
        "settings": settings,
        "rows": rows,
    }


def table_markdown(table: dict[str, Any]) -> str:
    """The table of :func:`make_table` as Markdown (ADE/FDE in metres)."""
    n = table["protocol"]["best_of"]

    def pair(a: float | None, b: float | None) -> str:
        return "n/a" if a is None or b is None else f"{a:.2f} / {b:.2f}"

    lines = [
        f"| scene | test samples | ours best-of-{n} ADE / FDE | ours most-likely ADE / FDE | "
        f"Trajectron++ best-of-20, published (leak) | Trajectron++ best-of-20, without leak (approx.) | "
        "const. velocity FDE |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for scene, row in table["rows"].items():
        o, p, f = row["ours"], row["trajectron_published"], row["trajectron_no_leak"]
        cv = o["fde_constant_velocity"]
        name = f"**{scene}**" if scene == "mean" else scene
        lines.append(
            f"| {name} | {o['samples']} | {pair(o[f'ade_best_of_{n}'], o[f'fde_best_of_{n}'])} | "
            f"{pair(o['ade_most_likely'], o['fde_most_likely'])} | {pair(p['ade'], p['fde'])} | "
            f"{pair(f['ade'], f['fde'])} | {'n/a' if cv is None else f'{cv:.2f}'} |"
        )
    s = table["settings"]
    cap = s["max_train_samples"]
    samples = "all training samples" if cap is None else f"at most {cap} scored training samples"
    lines += [
        "",
        f"ETH/UCY, {OBSERVED_FRAMES} observed + {PREDICTED_FRAMES} predicted frames (dt {DT_S} s), ADE over "
        f"the {PREDICTED_FRAMES} steps, FDE at the last, metres. Ours: backward differences (no future "
        f"leak), {s['epochs']} epochs, {samples} per fold, seed {s['seed']}.",
    ]
    return "\n".join(lines) + "\n"


def _settings_of(
    config: CVAEConfig, features: FeatureConfig, max_train_samples: int | None
) -> dict[str, Any]:
    """What a fold's results depend on (threads do not change them)."""
    cvae = {k: v for k, v in config.to_json().items() if k != "torch_threads"}
    return {
        "cvae": cvae,
        "features": features.to_json(),
        "max_train_samples": max_train_samples,
    }


def _read_settings(run_json: Path) -> dict[str, Any] | None:
    """A fold's saved settings as the current code reads them (fields added since at their defaults)."""
    from drarl_sumo.reasoning.cvae import CVAEConfig

    try:
        saved = json.loads(run_json.read_text())
        config = CVAEConfig.from_json(saved["cvae"])
        features = FeatureConfig.from_json(saved["features"])
        settings = _settings_of(config, features, saved["max_train_samples"]) | {"scene": saved["scene"]}
    except (ValueError, KeyError, TypeError, ConfigError):
        return None
    return json.loads(json.dumps(settings))


def run_fold(
    root: Path,
    scene: str,
    out_dir: Path,
    config: CVAEConfig,
    features: FeatureConfig = ETHUCY_FEATURES,
    *,
    max_train_samples: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train on ``<scene>/train`` (loss curve on ``<scene>/val``), score on ``<scene>/test``.

    Writes ``out_dir`` = fit's outputs (``predictor.pt``, ``config.json``, ``metrics.jsonl``,
    ``loss_curve.png``, ``eval.json`` on val) plus ``run.json`` (the settings), ``data.json``
    (files and sample counts) and ``test_eval.json`` (the test metrics). Resumable: with
    ``test_eval.json`` present the fold is read back; with fit's ``eval.json`` and the
    predictor present only the test evaluation runs; otherwise training continues from fit's
    last epoch checkpoint, if any. A ``run.json`` written by older code still matches when the
    settings added since are at their defaults.

    Args:
        root: the folder of the scene folders.
        scene: the held-out scene.
        out_dir: the fold's folder.
        config: the :class:`~drarl_sumo.reasoning.cvae.CVAEConfig`.
        features: feature settings.
        max_train_samples: training subsample (:func:`draw_targets`; None: all).
        progress: tqdm bars.

    Returns:
        The test metrics (:func:`~drarl_sumo.reasoning.cvae.evaluate` plus ``scene``,
        ``eval_seconds``).

    Raises:
        ConfigError: ``out_dir`` holds a fold made with other settings, or a split has no file.
        CaseFormatError: a bad file.
    """
    import torch

    from drarl_sumo.durable import write_text_atomic
    from drarl_sumo.reasoning.cvae import evaluate, fit, load_predictor

    out_dir = Path(out_dir)
    settings = _settings_of(config, features, max_train_samples) | {"scene": scene}
    run_json = out_dir / "run.json"
    if run_json.is_file():
        if _read_settings(run_json) != json.loads(json.dumps(settings)):
            raise ConfigError(
                f"{out_dir} holds an ETH/UCY fold made with other settings (see {run_json}); "
                f"use another output folder or delete it"
            )
        if (out_dir / "test_eval.json").is_file():
            return json.loads((out_dir / "test_eval.json").read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_json, json.dumps(settings, indent=2))
    train, train_src = load_split(root / scene / "train", features, first_episode=0, root=root)
    val, val_src = load_split(root / scene / "val", features, first_episode=len(train_src), root=root)
    test, test_src = load_split(
        root / scene / "test", features, first_episode=len(train_src) + len(val_src), root=root
    )
    drawn = draw_targets(train, max_train_samples, config.seed)
    data = {
        "scene": scene,
        "train_scored_available": int(train["target_valid"].sum()),
        "train_scored": int(drawn["target_valid"].sum()),
        "val_scored": int(val["target_valid"].sum()),
        "test_scored": int(test["target_valid"].sum()),
        "files": {"train": train_src, "val": val_src, "test": test_src},
    }
    write_text_atomic(out_dir / "data.json", json.dumps(data, indent=2))
    if (out_dir / "eval.json").is_file() and (out_dir / "predictor.pt").is_file():
        model = load_predictor(out_dir / "predictor.pt")
    else:
        fit(drawn, val, config, out_dir, features=features, progress=progress, resume=True)
        model = load_predictor(out_dir / "predictor.pt")
    torch.set_num_threads(config.torch_threads)
    start = time.perf_counter()
    metrics = evaluate(model, test, progress=progress)
    result = {"scene": scene, **metrics, "eval_seconds": time.perf_counter() - start}
    write_text_atomic(out_dir / "test_eval.json", json.dumps(result, indent=2))
    return result


def run_ethucy(
    data_dir: Path | str,
    out_dir: Path | str,
    scenes: Iterable[str] = SCENES,
    epochs: int = DEFAULT_EPOCHS,
    max_train_samples: int | None = DEFAULT_MAX_TRAIN_SAMPLES,
    seed: int = 0,
    progress: bool = True,
    *,
    threads: int = 1,
    config: CVAEConfig | None = None,
    features: FeatureConfig = ETHUCY_FEATURES,
) -> dict[str, Any]:
    """Leave-one-scene-out on ETH/UCY: one predictor per held-out scene, and the table.

    Writes ``out_dir/<scene>/`` (:func:`run_fold`) and, after every fold, ``out_dir/table.json``
    (:func:`make_table`) and ``out_dir/table.md`` (:func:`table_markdown`). Folds already done
    (``test_eval.json``) are read back, not retrained.

    Args:
        data_dir: the ETH/UCY folder (holding ``raw/``) or its ``raw/`` folder.
        out_dir: output folder.
        scenes: held-out scenes to run.
        epochs: CVAE epochs per fold.
        max_train_samples: scored training samples per fold (None: all).
        seed: weights, subsample and evaluation seed.
        progress: tqdm bars.
        threads: torch threads.
        config: base :class:`~drarl_sumo.reasoning.cvae.CVAEConfig` (default: the CVAE's defaults
            with ``gamma = 12``, ``frame_s = 0.4``); ``epochs``, ``seed`` and ``threads``
            override its fields.
        features: feature settings (default :data:`ETHUCY_FEATURES`).

    Returns:
        The table (as written to ``table.json``).

    Raises:
        ConfigError: bad arguments, missing data, or an output folder made with other settings.
        CaseFormatError: a bad file.
    """
    from tqdm import tqdm

    from drarl_sumo.durable import write_text_atomic
    from drarl_sumo.reasoning.cvae import CVAEConfig

    scenes = _check_scenes(scenes)
    if max_train_samples is not None and (
        isinstance(max_train_samples, bool) or not isinstance(max_train_samples, int) or max_train_samples < 1
    ):
        raise ConfigError(f"max_train_samples = {max_train_samples!r} (must be None or an integer >= 1)")
    base = CVAEConfig(gamma=features.gamma, frame_s=features.frame_s) if config is None else config
    config = replace(base, epochs=epochs, seed=seed, torch_threads=threads)
    root = resolve_data_root(data_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"epochs": epochs, "max_train_samples": max_train_samples, "seed": seed, "data": str(root)}
    results: dict[str, dict[str, Any]] = {}
    table: dict[str, Any] = make_table(results, config.eval_best_of, settings)
    bar = tqdm(scenes, desc="ethucy folds", unit="fold", disable=bar_disable(progress))
    for scene in bar:
        bar.set_postfix(scene=scene)
        results[scene] = run_fold(
            root, scene, out / scene, config, features, max_train_samples=max_train_samples, progress=progress
        )
        table = make_table(results, config.eval_best_of, settings)
        write_text_atomic(out / "table.json", json.dumps(table, indent=2))
        write_text_atomic(out / "table.md", table_markdown(table))
    return table


# ======================================================================================= CLI
