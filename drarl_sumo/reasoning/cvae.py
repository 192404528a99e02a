"""The trajectory predictor ``N_D``: a Trajectron++-style CVAE (paper §IV-B; Salzmann et al. 2020).

For one object at reasoning frame ``t`` (a sample of :mod:`drarl_sumo.reasoning.features`) the
model gives ``p(y | x)``, the distribution of the object's positions ``y_1 .. y_gamma`` at the
next ``gamma`` reasoning frames, in the sample's local frame (origin = the object at ``t``):

    p(y | x) = sum_z p_psi(y | x, z) p_theta(z | x),       z in {0, .., Z - 1}  (Z = 25)

**Encoder** (``x``). A GRU runs over the object's ``R = c + 1`` past rows (a masked row keeps
the previous hidden state); a kind embedding is added; a shared GRU encodes every neighbour's
rows, a per-neighbour MLP adds its kind one-hot (the ego has its own column) and masked
dot-product attention, queried by the object's own encoding, pools the ``K`` slots (empty
slots get no weight). ``x = [h_history, e_kind, h_neighbours]``.

**Latent.** ``p(z | x)`` and ``q(z | x, y)`` are categorical over ``Z`` values; ``q`` also
sees the future displacements (those that are known, with a presence flag each).

**Decoder.** A GRU unrolled over the ``gamma`` steps from an initial state made of ``(x, z)``
outputs, per step ``k``, a bivariate Gaussian over the object's controls ``u_k``: mean (2),
log standard deviation (2, clamped to ``[log_std_min, log_std_max]``) and correlation (1,
``0.99 * tanh``). The decoder does not feed sampled controls back, so given ``(x, z)`` the
controls of different steps are independent Gaussians; that is what lets the model compute the
``Z`` decoder outputs once per sample and draw any number of futures from them at the cost of
a few element-wise operations (:func:`sample_future`).

**Dynamics** (integration of the controls into positions, frame ``dt = frame_s``), by kind:

* vehicle, cyclist (and the ego, should it ever be a sample): a *unicycle*. State: position,
  heading ``phi``, longitudinal speed ``v``; controls ``u = (a, omega)``: longitudinal
  acceleration [m/s^2] and heading rate [rad/s], held constant over a frame. The step is the
  exact integral of ``p' = v(s) (cos phi(s), sin phi(s))`` with ``v(s) = v + a s`` and
  ``phi(s) = phi + omega s`` (:func:`unicycle_step`; a Taylor series near ``omega = 0``, so it
  stays exact where Trajectron++'s integrator drops the heading update). The start state
  comes from the last past row: ``phi_0 = atan2(sin_yaw, cos_yaw)``, ``v_0`` = the velocity
  projected on that heading (signed, so a reversing car keeps going backwards).
* pedestrian: a *single integrator*: controls = velocity ``(vx, vy)`` [m/s], ``y_k = y_{k-1}
  + u_k dt``; the decoder's mean is a correction added to the current velocity.
* static (parked car, debris): not learned. Such an object stays put: every step is
  ``N(0, static_std_m**2 I)`` (default 0.1 m). A learned spread would collapse to 0 on logs
  in which static objects never move (and a moved static object should be OOD anyway); a fixed
  spread well above rounding and well below any real motion keeps the KDE of the OOD test
  finite and flags every displacement beyond a few tenths of a metre. Static samples do not
  enter the loss and are left out of the headline metrics (they are reported per kind).

**Likelihood.** Gaussian controls pushed through the nonlinear unicycle are not Gaussian in
position. As in Trajectron++ (``Unicycle.integrate_distribution``) the training density is
the linearisation: the mean controls are integrated exactly and the state covariance is
propagated with the analytic Jacobians, ``P_k = A_k P_{k-1} A_k^T + B_k Sigma_u,k B_k^T``
(``P_0 = 0``); the position block of ``P_k`` gives a Gaussian per step. For pedestrians the
map is linear and the Gaussian exact. An isotropic position noise of ``position_noise_m``
(default 2 cm) is added to every moving step, in the density and in the samples alike; it
keeps the covariance of a standing vehicle (whose unicycle cannot move sideways) invertible.
The samples are the exact nonlinear integration of sampled controls; their spread matches
the linearised Gaussian to first order in the control spread (see the tests).

**Training** maximises the ELBO with the expectation over ``q`` computed exactly (sum over
all ``Z`` values, not a sample):

    ELBO = sum_z q(z|x,y) sum_k log N(y_k; mu_zk, Sigma_zk)  -  beta * KL(q(z|x,y) || p(z|x))

with ``beta`` annealed from ``kl_start`` to ``kl_end`` (:func:`kl_annealing`, a sigmoid of the
optimiser step as in Trajectron++). The history dataset holds the displacement at ``gamma``
(``target``); the earlier steps are found from the same object's sample at ``t + k`` frames
when it exists (:func:`future_from_samples`) and are supervised where known.

**Metrics** (:func:`evaluate`): best-of-20 and most-likely (``argmax_z p(z|x)``, mean
controls) ADE/FDE, NLL at ``gamma`` of the linearised mixture ``sum_z p(z|x) N(y_gamma;
mu_z, Sigma_z)``, and the KDE NLL at ``gamma`` of 1000 samples (the density the OOD test
actually uses), next to constant-position and constant-velocity FDE baselines.

All units SI; torch CPU, float32; everything seeded.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from drarl_sumo.durable import write_bytes_atomic, write_text_atomic
from drarl_sumo.errors import ConfigError, int_at_least
from drarl_sumo.progress import bar_disable
from drarl_sumo.reasoning.features import EGO_KIND, FEATURES, KINDS, MAP_KEY, FeatureConfig

#: File format tag of ``predictor.pt``.
PREDICTOR_FORMAT = "drarl.cvae/1"
#: Model input keys of a batch (the features of :func:`drarl_sumo.reasoning.features.sample_features`).
INPUT_KEYS = ("past", "past_mask", "kind", "neighbour_past", "neighbour_mask", "neighbour_kind")
#: Dynamics classes.
UNICYCLE, SINGLE_INTEGRATOR, STATIC = 0, 1, 2
#: Dynamics class of each entry of :data:`KINDS` (vehicle, pedestrian, cyclist, static, ego).
KIND_DYNAMICS = tuple(
    {"pedestrian": SINGLE_INTEGRATOR, "static": STATIC}.get(kind, UNICYCLE) for kind in KINDS
)
#: Fixed input scales of the :data:`FEATURES` (m, m, m/s, m/s, m/s^2, m/s^2, 1, 1).
FEATURE_SCALE = (10.0, 10.0, 10.0, 10.0, 3.0, 3.0, 1.0, 1.0)
_FUTURE_SCALE_M = 10.0
_MAX_CORRELATION = 0.99
_SERIES_MAX_THETA = 1.0  # |omega dt| up to which the phase moments use their Taylor series
_SERIES_TERMS = 7
_LOG_2PI = math.log(2.0 * math.pi)
_F = {name: k for k, name in enumerate(FEATURES)}
_KL_SCHEDULES = ("sigmoid", "linear", "constant")


# ==================================================================================== config


@dataclass(frozen=True)
class CVAEConfig:
    """Architecture, dynamics and training settings of the predictor; saved with every checkpoint.

    Attributes:
        history_hidden: GRU size of the object's history encoder.
        neighbour_hidden: GRU and edge size of the neighbour encoder.
        kind_embedding: size of the kind embedding.
        latent_values: ``Z``, values of the discrete latent ``z`` (Trajectron++: 25).
        latent_hidden: hidden size of the ``p(z|x)`` and ``q(z|x,y)`` MLPs (and of ``q``'s
            future encoder).
        decoder_hidden: GRU size of the decoder.
        log_std_min, log_std_max: clamp of the controls' log standard deviations.
        position_noise_m: isotropic position noise added to every moving step [m].
        static_std_m: spread of a static object's position at every step [m].
        frame_s: duration of one prediction step (one reasoning frame) [s].
        gamma: prediction steps; the OOD test uses the last one.
        kl_schedule: ``"sigmoid"`` (Trajectron++), ``"linear"`` or ``"constant"`` (``kl_end``).
        kl_start, kl_end: KL weight ``beta`` before and after the annealing.
        kl_crossover_steps: optimiser step at which ``beta`` is half-way.
        kl_width_steps: sigmoid: its scale (``beta`` goes from 12 % to 88 % of the way over
            ``4 * kl_width_steps``); linear: the ramp runs from ``crossover - width`` to
            ``crossover + width``.
        lr: Adam learning rate.
        lr_decay: learning-rate factor per epoch.
        batch_size: samples per optimiser step.
        epochs: passes over the training samples.
        grad_clip: gradient-norm clip (0 disables).
        seed: seed of the weights, the shuffling and the evaluation samples.
        torch_threads: intra-op threads used by :func:`fit`.
        eval_best_of: samples of the best-of-N ADE/FDE.
        eval_kde_samples: samples of the KDE NLL (0 skips it).
        marginal_weight: weight of the exact mixture NLL ``-log sum_z p(z|x) p(y|x,z)`` added
            to the negative ELBO (0: the plain ELBO).
        map_hidden: size of the map encoding (a small CNN over the sample's map patch, see
            ``FeatureConfig.map_cells``) joined to ``x``; 0: no map input.
    """

    history_hidden: int = 32
    neighbour_hidden: int = 32
    kind_embedding: int = 8
    latent_values: int = 25
    latent_hidden: int = 32
    decoder_hidden: int = 64
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    position_noise_m: float = 0.02
    static_std_m: float = 0.1
    frame_s: float = 0.5
    gamma: int = 2
    kl_schedule: str = "sigmoid"
    kl_start: float = 0.0
    kl_end: float = 1.0
    kl_crossover_steps: int = 500
    kl_width_steps: int = 100
    lr: float = 3e-3
    lr_decay: float = 0.95
    batch_size: int = 256
    epochs: int = 20
    grad_clip: float = 1.0
    seed: int = 0
    torch_threads: int = 1
    eval_best_of: int = 20
    eval_kde_samples: int = 1000
    marginal_weight: float = 0.0
    map_hidden: int = 0

    def __post_init__(self) -> None:
        minimum = {"seed": 0, "eval_kde_samples": 0, "kl_crossover_steps": 0, "latent_values": 2}
        minimum["map_hidden"] = 0
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "int":
                int_at_least(f"CVAEConfig.{f.name}", value, minimum.get(f.name, 1))
            elif f.type == "float":
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                if not ok:
                    raise ConfigError(f"CVAEConfig.{f.name} = {value!r} (must be a finite number)")
                object.__setattr__(self, f.name, float(value))
        positive = ("position_noise_m", "static_std_m", "frame_s", "lr", "lr_decay")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"CVAEConfig.{name} = {getattr(self, name)!r} (must be > 0)")
        for name in ("kl_start", "kl_end", "grad_clip", "marginal_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"CVAEConfig.{name} = {getattr(self, name)!r} (must be >= 0)")
        if self.log_std_min >= self.log_std_max:
            raise ConfigError(
                f"CVAEConfig.log_std_min = {self.log_std_min!r} "
                f"(must be < log_std_max = {self.log_std_max!r})"
            )
        if self.kl_schedule not in _KL_SCHEDULES:
            raise ConfigError(
                f"CVAEConfig.kl_schedule = {self.kl_schedule!r} (one of {', '.join(_KL_SCHEDULES)})"
            )
        if self.eval_kde_samples == 1:
            raise ConfigError("CVAEConfig.eval_kde_samples = 1 (must be 0 or >= 2)")

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-able dict (:meth:`from_json` reads it back)."""
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CVAEConfig:
        """A config from a dict (JSON or a TOML table); unknown keys are an error.

        Raises:
            ConfigError: an unknown key or a bad value (named).
        """
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"unknown CVAEConfig fields: {unknown}")
        return cls(**dict(data))


def kl_annealing(config: CVAEConfig, step: int) -> float:
    """The KL weight ``beta`` at optimiser step ``step`` (0-based).

    Sigmoid (Trajectron++): ``start + (end - start) * sigmoid((step - crossover) / width)``;
    linear: a straight ramp from ``crossover - width`` to ``crossover + width``; constant:
    ``kl_end`` throughout. Monotone in ``step``, equal to the mid-point at the crossover.
    """
    lo, hi = config.kl_start, config.kl_end
    if config.kl_schedule == "constant":
        return hi
    u = (step - config.kl_crossover_steps) / config.kl_width_steps
    if config.kl_schedule == "linear":
        frac = min(max(0.5 + 0.5 * u, 0.0), 1.0)
    else:  # a sigmoid that cannot overflow
        frac = 1.0 / (1.0 + math.exp(-u)) if u >= 0 else math.exp(u) / (1.0 + math.exp(u))
    return lo + (hi - lo) * frac


# ================================================================================== dynamics


def _phase_moments(theta: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Real and imaginary parts of ``E_n(theta) = int_0^1 u^n exp(i theta u) du``, n = 0, 1, 2.

    Returns ``(re0, im0, re1, im1, re2, im2)``. For ``|theta| <= 1`` the Taylor series
    ``E_n = sum_m (i theta)^m / (m! (m + n + 1))`` (7 terms: error < 1e-12), beyond it the
    closed form ``E_0 = (e^{i theta} - 1) / (i theta)``, ``E_n = (e^{i theta} - n E_{n-1}) /
    (i theta)``. Both branches only see safe arguments, so gradients stay finite.
    """
    small = theta.abs() <= _SERIES_MAX_THETA
    ts = torch.where(small, theta, torch.zeros_like(theta))
    t2 = ts * ts
    series = []
    for n in range(3):
        re = torch.zeros_like(ts)
        im = torch.zeros_like(ts)
        for k in reversed(range(_SERIES_TERMS)):  # Horner in theta^2
            sign = -1.0 if k % 2 else 1.0
            re = re * t2 + sign / (math.factorial(2 * k) * (2 * k + n + 1))
            im = im * t2 + sign / (math.factorial(2 * k + 1) * (2 * k + n + 2))
        series += [re, im * ts]
    tl = torch.where(small, torch.ones_like(theta), theta)
    c, s = torch.cos(tl), torch.sin(tl)
    closed = []
    re_prev = im_prev = None
    for n in range(3):
        # (A + iB) / (i t) = (B - iA) / t with A + iB = e^{it} - n E_{n-1} (E_{-1} term absent: -1).
        a = c - (n * re_prev if n else 1.0)
        b = s - (n * im_prev if n else 0.0)
        re_prev, im_prev = b / tl, -a / tl
        closed += [re_prev, im_prev]
    return tuple(torch.where(small, sv, cv) for sv, cv in zip(series, closed, strict=True))


class UnicycleState(NamedTuple):
    """Unicycle state, each ``(...)``: position ``x, y`` [m], heading ``phi`` [rad], speed ``v`` [m/s]."""

    x: torch.Tensor
    y: torch.Tensor
    phi: torch.Tensor
    v: torch.Tensor


def _rotate(phi_c: torch.Tensor, phi_s: torch.Tensor, re: torch.Tensor, im: torch.Tensor) -> tuple:
    return phi_c * re - phi_s * im, phi_s * re + phi_c * im


def unicycle_step(
    state: UnicycleState, accel: torch.Tensor, omega: torch.Tensor, dt: float, *, jacobians: bool = False
) -> tuple[UnicycleState, torch.Tensor | None, torch.Tensor | None]:
    """One exact unicycle step with constant acceleration and heading rate over ``dt``.

    ``v(s) = v + a s``, ``phi(s) = phi + omega s``, ``p(dt) = p + int_0^dt v(s) (cos phi(s),
    sin phi(s)) ds = p + e^{i phi} (v dt E_0 + a dt^2 E_1)`` with ``E_n`` of
    :func:`_phase_moments` at ``theta = omega dt``.

    Args:
        state: the state before the step, tensors of one shape ``(...)``.
        accel: (...) longitudinal acceleration [m/s^2].
        omega: (...) heading rate [rad/s].
        dt: step [s].
        jacobians: also return ``A = d state' / d state`` (..., 4, 4) (order x, y, phi, v) and
            ``B = d state' / d (a, omega)`` (..., 4, 2).

    Returns:
        The state after the step, and ``A``, ``B`` (None unless ``jacobians``).
    """
    re0, im0, re1, im1, re2, im2 = _phase_moments(omega * dt)
    c, s = torch.cos(state.phi), torch.sin(state.phi)
    d_re = state.v * dt * re0 + accel * dt**2 * re1
    d_im = state.v * dt * im0 + accel * dt**2 * im1
    dx, dy = _rotate(c, s, d_re, d_im)
    new = UnicycleState(state.x + dx, state.y + dy, state.phi + omega * dt, state.v + accel * dt)
    if not jacobians:
        return new, None, None
    zero, one = torch.zeros_like(dx), torch.ones_like(dx)
    dv_x, dv_y = _rotate(c, s, dt * re0, dt * im0)  # d p' / d v
    da_x, da_y = _rotate(c, s, dt**2 * re1, dt**2 * im1)  # d p' / d a
    g_re = state.v * dt * re1 + accel * dt**2 * re2  # d E_n / d theta = i E_{n+1}
    g_im = state.v * dt * im1 + accel * dt**2 * im2
    dw_x, dw_y = _rotate(c, s, -g_im * dt, g_re * dt)  # d p' / d omega
    A = torch.stack(
        [
            torch.stack([one, zero, -dy, dv_x], -1),
            torch.stack([zero, one, dx, dv_y], -1),
            torch.stack([zero, zero, one, zero], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )
    B = torch.stack(
        [
            torch.stack([da_x, dw_x], -1),
            torch.stack([da_y, dw_y], -1),
            torch.stack([zero, dt * one], -1),
            torch.stack([dt * one, zero], -1),
        ],
        -2,
    )
    return new, A, B


def integrate_unicycle(
    phi0: torch.Tensor, v0: torch.Tensor, controls: torch.Tensor, dt: float
) -> torch.Tensor:
    """Positions of a unicycle starting at the origin, under piecewise-constant controls.

    Args:
        phi0: (...) start heading [rad]; v0: (...) start speed [m/s].
        controls: (..., G, 2) ``(a [m/s^2], omega [rad/s])`` per step.
        dt: step [s].

    Returns:
        (..., G, 2) positions after each step [m].
    """
    zero = torch.zeros_like(controls[..., 0, 0])
    state = UnicycleState(zero, zero, phi0 + zero, v0 + zero)
    out = []
    for k in range(controls.shape[-2]):
        state, _, _ = unicycle_step(state, controls[..., k, 0], controls[..., k, 1], dt)
        out.append(torch.stack([state.x, state.y], -1))
    return torch.stack(out, -2)


def unicycle_gaussian(
    phi0: torch.Tensor, v0: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linearised Gaussian over the positions of a unicycle with independent Gaussian controls.

    The mean controls are integrated exactly; the state covariance follows ``P_k = A_k P_{k-1}
    A_k^T + B_k Sigma_k B_k^T`` from ``P_0 = 0`` with the Jacobians at the mean.

    Args:
        phi0, v0: (...) start heading [rad] and speed [m/s].
        mean: (..., G, 2) control means ``(a, omega)``; cov: (..., G, 2, 2) their covariances.
        dt: step [s].

    Returns:
        (..., G, 2) position means [m] and (..., G, 2, 2) position covariances [m^2].
    """
    zero = torch.zeros_like(mean[..., 0, 0])
    state = UnicycleState(zero, zero, phi0 + zero, v0 + zero)
    P = torch.zeros((*zero.shape, 4, 4), dtype=mean.dtype)
    means, covs = [], []
    for k in range(mean.shape[-2]):
        state, A, B = unicycle_step(state, mean[..., k, 0], mean[..., k, 1], dt, jacobians=True)
        P = A @ P @ A.transpose(-1, -2) + B @ cov[..., k, :, :] @ B.transpose(-1, -2)
        means.append(torch.stack([state.x, state.y], -1))
        covs.append(P[..., :2, :2])
    return torch.stack(means, -2), torch.stack(covs, -3)


def integrate_single(controls: torch.Tensor, dt: float) -> torch.Tensor:
    """Positions of a single integrator from the origin: (..., G, 2) velocities -> (..., G, 2) [m]."""
    return torch.cumsum(controls, dim=-2) * dt


def single_gaussian(mean: torch.Tensor, cov: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact Gaussian over single-integrator positions: (..., G, 2), (..., G, 2, 2) -> same shapes."""
    return torch.cumsum(mean, dim=-2) * dt, torch.cumsum(cov, dim=-3) * dt**2


def _control_cov(log_std: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    s = torch.exp(log_std)
    off = rho * s[..., 0] * s[..., 1]
    return torch.stack([torch.stack([s[..., 0] ** 2, off], -1), torch.stack([off, s[..., 1] ** 2], -1)], -2)


def gaussian2_logpdf(y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """Log density of bivariate Gaussians: y, mean (..., 2), cov (..., 2, 2) -> (...) [log 1/m^2]."""
    d0, d1 = y[..., 0] - mean[..., 0], y[..., 1] - mean[..., 1]
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * c - b * b
    maha = (c * d0 * d0 - 2.0 * b * d0 * d1 + a * d1 * d1) / det
    return -0.5 * maha - 0.5 * torch.log(det) - _LOG_2PI


# ===================================================================================== batch


def future_from_samples(samples: Mapping[str, np.ndarray], frame_step: int, gamma: int) -> np.ndarray:
    """The displacements at all ``gamma`` future frames, in each sample's local frame.

    The last one is ``target``. Step ``k < gamma`` is read off the same object's sample at
    frame ``t + k * frame_step`` of the same object (same ``object`` and, where the keys
    exist, the same ``episode`` and ``worker``: samples of several episodes need them): its
    ``origin`` minus this sample's, rotated into this sample's frame. NaN where that sample
    does not exist or the bookkeeping keys are missing.

    Args:
        samples: arrays of :func:`~drarl_sumo.reasoning.features.sample_features` /
            :class:`~drarl_sumo.reasoning.features.HistoryDataset` (``target`` needed).
        frame_step: native frames per reasoning frame.
        gamma: future steps.

    Returns:
        (S, gamma, 2) float32 [m].
    """
    target = np.asarray(samples["target"], dtype=np.float64)
    S = target.shape[0]
    out = np.full((S, gamma, 2), np.nan)
    out[:, -1] = target
    if gamma == 1 or S == 0 or not all(k in samples for k in ("object", "frame", "origin", "frame_yaw")):
        return out.astype(np.float32)
    group_cols = [
        np.asarray(samples[k], dtype=np.int64) for k in ("episode", "worker", "object") if k in samples
    ]
    _, group = np.unique(np.stack(group_cols, axis=1), axis=0, return_inverse=True)
    frame = np.asarray(samples["frame"], dtype=np.int64)
    span = int(frame.max()) + gamma * frame_step + 1
    key = group.reshape(-1).astype(np.int64) * span + frame
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    origin = np.asarray(samples["origin"], dtype=np.float64)
    yaw = np.asarray(samples["frame_yaw"], dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    for k in range(1, gamma):
        want = key + k * frame_step
        pos = np.minimum(np.searchsorted(sorted_key, want), S - 1)
        hit = sorted_key[pos] == want
        j = order[pos]
        d = origin[j] - origin
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)
        out[:, k - 1] = np.where(hit[:, None], local, np.nan)
    return out.astype(np.float32)


def batch_from_samples(
    samples: Mapping[str, Any], *, gamma: int | None = None, frame_step: int | None = None
) -> dict[str, torch.Tensor]:
    """Model tensors from sample arrays (numpy or torch), checked.

    Args:
        samples: at least :data:`INPUT_KEYS` (shapes of
            :func:`~drarl_sumo.reasoning.features.sample_features`); with ``target`` and a
            ``gamma``, also the supervision.
        gamma: prediction steps; needed for ``future``.
        frame_step: native frames per reasoning frame, to find the intermediate future steps
            (:func:`future_from_samples`); None leaves them unknown. A ``future_steps`` key
            (S, gamma, 2) in ``samples`` (NaN where unknown) is used instead when present.

    Returns:
        ``past`` (B, R, 8), ``past_mask`` (B, R), ``kind`` (B, 5), ``neighbour_past``
        (B, K, R, 8), ``neighbour_mask`` (B, K, R), ``neighbour_kind`` (B, K, 5), ``dynamics``
        (B,) int64 class; with a target also ``future`` (B, G, 2) (0 where unknown) and
        ``future_mask`` (B, G) bool.

    Raises:
        ConfigError: a missing key, a wrong shape or a non-finite input (named).
    """
    missing = [k for k in INPUT_KEYS if k not in samples]
    if missing:
        raise ConfigError(f"batch: missing keys {missing} (expected {list(INPUT_KEYS)})")
    out = {}
    for k in INPUT_KEYS:
        v = samples[k]
        t = v.detach().cpu() if isinstance(v, torch.Tensor) else torch.from_numpy(np.asarray(v))
        out[k] = t.bool() if k.endswith("_mask") else t.float()
    if MAP_KEY in samples:
        v = samples[MAP_KEY]
        m = v.detach().cpu() if isinstance(v, torch.Tensor) else torch.from_numpy(np.asarray(v))
        out[MAP_KEY] = m.float() / 255.0 if m.dtype == torch.uint8 else m.float()
    _check_shapes(out)
    kind = out["kind"]
    if kind.shape[0] and not torch.all(kind.sum(-1) == 1):
        bad = int(torch.nonzero(kind.sum(-1) != 1)[0, 0])
        raise ConfigError(f"batch['kind'][{bad}] = {kind[bad].tolist()} (expected a one-hot row)")
    out["dynamics"] = torch.tensor(KIND_DYNAMICS, dtype=torch.int64)[kind.argmax(-1)]
    if "target" in samples and gamma is not None:
        np_samples = {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in samples.items()}
        if "future_steps" in np_samples:  # precomputed (e.g. before the samples were subsampled)
            fut = np.asarray(np_samples["future_steps"], dtype=np.float32)
            if fut.shape != (kind.shape[0], gamma, 2):
                raise ConfigError(
                    f"batch['future_steps']: expected shape ({kind.shape[0]}, {gamma}, 2), got {fut.shape}"
                )
        elif frame_step:
            fut = future_from_samples(np_samples, frame_step, gamma)
        else:
            fut = np.full((kind.shape[0], gamma, 2), np.nan, np.float32)
            fut[:, -1] = np.asarray(np_samples["target"], dtype=np.float32)
        fut_t = torch.from_numpy(fut)
        mask = torch.isfinite(fut_t).all(-1)
        out["future"] = torch.where(mask[..., None], fut_t, torch.zeros_like(fut_t))
        out["future_mask"] = mask
    return out


def _check_shapes(t: dict[str, torch.Tensor]) -> None:
    if t["past"].dim() != 3 or t["past"].shape[2] != len(FEATURES) or t["past"].shape[1] < 1:
        raise ConfigError(
            f"batch['past']: expected shape (B, R, {len(FEATURES)}), got {tuple(t['past'].shape)}"
        )
    B, R, _ = t["past"].shape
    K = t["neighbour_past"].shape[1] if t["neighbour_past"].dim() == 4 else 0
    want = {
        "past_mask": (B, R),
        "kind": (B, len(KINDS)),
        "neighbour_past": (B, K, R, len(FEATURES)),
        "neighbour_mask": (B, K, R),
        "neighbour_kind": (B, K, len(KINDS)),
    }
    for k, shape in want.items():
        if tuple(t[k].shape) != shape or K < 1:
            raise ConfigError(f"batch[{k!r}]: expected shape {shape}, got {tuple(t[k].shape)}")
    if MAP_KEY in t and (t[MAP_KEY].dim() != 4 or t[MAP_KEY].shape[0] != B):
        got = tuple(t[MAP_KEY].shape)
        raise ConfigError(f"batch[{MAP_KEY!r}]: expected shape (B={B}, C, G, G), got {got}")
    for k in ("past", "kind", "neighbour_past", "neighbour_kind", MAP_KEY):
        if k in t and not torch.isfinite(t[k]).all():
            idx = tuple(torch.nonzero(~torch.isfinite(t[k]))[0].tolist())
            raise ConfigError(f"batch[{k!r}]{list(idx)} = {t[k][idx].item()} (must be finite)")


def _rows(batch: Mapping[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[idx] for k, v in batch.items()}


# ===================================================================================== model


class _Encoded(NamedTuple):
    x: torch.Tensor  # (B, Dx) encoding
    dynamics: torch.Tensor  # (B,) class
    phi0: torch.Tensor  # (B,) heading at t [rad]
    v0: torch.Tensor  # (B,) longitudinal speed at t [m/s]
    vel0: torch.Tensor  # (B, 2) velocity at t [m/s]


class ControlGaussians(NamedTuple):
    """Per-``z`` Gaussians over the controls: mean (B, Z, G, 2), log_std (B, Z, G, 2), rho (B, Z, G)."""

    mean: torch.Tensor
    log_std: torch.Tensor
    rho: torch.Tensor


class _MaskedGRU(nn.Module):
    """A GRU cell over rows; a masked row keeps the previous hidden state."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.cell = nn.GRUCell(len(FEATURES), hidden)
        self.register_buffer("scale", torch.tensor(FEATURE_SCALE), persistent=False)

    def forward(self, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(N, R, 8) features, (N, R) mask -> (N, hidden) final state."""
        h = rows.new_zeros(rows.shape[0], self.cell.hidden_size)
        scaled = rows / self.scale
        for r in range(rows.shape[1]):
            h = torch.where(mask[:, r, None], self.cell(scaled[:, r], h), h)
        return h


class TrajectoryCVAE(nn.Module):
    """Trajectron++-style CVAE over ``gamma`` future positions of one object (see the module doc).

    Names follow the paper's notation: :meth:`encode` gives ``x``, :meth:`p_z_x` and
    :meth:`q_z_xy` the latent's logits, :meth:`p_u_xz` the Gaussians over controls and
    :meth:`p_y_xz` those over positions.

    Args:
        config: architecture and dynamics settings.
        features: the feature settings the model is trained on (kept for the checkpoint and
            the reasoning; not used by the computation).

    Attributes:
        config, features: as given.
    """

    def __init__(self, config: CVAEConfig | None = None, features: FeatureConfig | None = None) -> None:
        super().__init__()
        self.config = CVAEConfig() if config is None else config
        self.features = features
        self.calibration = None  # a reasoning.tail.TailCalibration, set by load_predictor
        cfg = self.config
        Hh, Hn, E, Z, Hl, Hd = (
            cfg.history_hidden,
            cfg.neighbour_hidden,
            cfg.kind_embedding,
            cfg.latent_values,
            cfg.latent_hidden,
            cfg.decoder_hidden,
        )
        C = len(KINDS)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.history = _MaskedGRU(Hh)
            self.kind_embed = nn.Linear(C, E)
            self.neighbour = _MaskedGRU(Hn)
            self.edge = nn.Sequential(nn.Linear(Hn + C + 1, Hn), nn.ReLU(), nn.Linear(Hn, Hn))
            self.query = nn.Linear(Hh + E, Hn)
            self.key = nn.Linear(Hn, Hn)
            self.map_enc = None
            if cfg.map_hidden:
                if features is None or not features.map_cells:
                    raise ConfigError(
                        f"CVAEConfig.map_hidden = {cfg.map_hidden} needs features with map patches "
                        "(FeatureConfig.map_cells > 0)"
                    )
                C_map, G, _ = features.map_shape
                g = (G // 2) // 2  # side after two 2x2 poolings
                if g < 1:
                    raise ConfigError(f"FeatureConfig.map_cells = {G} (the map encoder needs >= 4)")
                self.map_enc = nn.Sequential(
                    nn.Conv2d(C_map, 8, 3, padding=1),
                    nn.ReLU(),
                    nn.MaxPool2d(2),
                    nn.Conv2d(8, 16, 3, padding=1),
                    nn.ReLU(),
                    nn.MaxPool2d(2),
                    nn.Flatten(),
                    nn.Linear(16 * g * g, cfg.map_hidden),
                    nn.ReLU(),
                )
            dx = Hh + E + Hn + cfg.map_hidden
            self.p_z = nn.Sequential(nn.Linear(dx, Hl), nn.ReLU(), nn.Linear(Hl, Z))
            self.future_enc = nn.Sequential(nn.Linear(3 * cfg.gamma, Hl), nn.ReLU())
            self.q_z = nn.Sequential(nn.Linear(dx + Hl, Hl), nn.ReLU(), nn.Linear(Hl, Z))
            # Decoder: Linear([x, onehot(z)]) split into an x part and a per-z part.
            self.dec_h0_x = nn.Linear(dx, Hd)
            self.dec_h0_z = nn.Embedding(Z, Hd)
            self.dec_in_x = nn.Linear(dx, 3 * Hd)
            self.dec_in_z = nn.Embedding(Z, 3 * Hd)
            self.dec_hh = nn.Linear(Hd, 3 * Hd)
            self.head = nn.Linear(Hd, 2 * 5)  # (unicycle, single integrator) x (mean 2, log-std 2, rho)
            for emb in (self.dec_h0_z, self.dec_in_z):
                nn.init.normal_(emb.weight, std=0.3)
            nn.init.normal_(self.head.weight, std=0.01)
            nn.init.zeros_(self.head.bias)

    # ------------------------------------------------------------------------- encoder
    def encode(self, batch: Mapping[str, torch.Tensor]) -> _Encoded:
        """``x`` and the start state of every sample of a :func:`batch_from_samples` batch."""
        past, mask = batch["past"], batch["past_mask"]
        B, K, R, Fn = batch["neighbour_past"].shape
        h = self.history(past, mask)
        e = self.kind_embed(batch["kind"])
        nb_h = self.neighbour(
            batch["neighbour_past"].reshape(B * K, R, Fn), batch["neighbour_mask"].reshape(B * K, R)
        )
        present = batch["neighbour_mask"].any(-1)  # (B, K)
        edge_in = torch.cat(
            [
                nb_h.reshape(B, K, nb_h.shape[-1]),
                batch["neighbour_kind"],
                batch["neighbour_mask"][..., -1:].float(),
            ],
            -1,
        )
        edges = self.edge(edge_in)  # (B, K, Hn)
        q = self.query(torch.cat([h, e], -1))  # (B, Hn)
        score = torch.einsum("bh,bkh->bk", q, self.key(edges)) / math.sqrt(edges.shape[-1])
        w = torch.softmax(score.masked_fill(~present, -1e9), -1) * present
        nb = torch.einsum("bk,bkh->bh", w, edges)
        last = past[:, -1]
        phi0 = torch.atan2(last[:, _F["sin_yaw"]], last[:, _F["cos_yaw"]])
        vel0 = last[:, _F["vx"] : _F["vy"] + 1]
        v0 = vel0[:, 0] * torch.cos(phi0) + vel0[:, 1] * torch.sin(phi0)
        dyn = batch["dynamics"] if "dynamics" in batch else _dynamics_of(batch["kind"])
        parts = [h, e, nb]
        if self.map_enc is not None:
            if MAP_KEY not in batch:
                raise ConfigError(
                    f"batch: no {MAP_KEY!r} (this predictor reads map patches: make the samples with "
                    "its FeatureConfig, on tracks that name their net)"
                )
            want = self.features.map_shape
            if tuple(batch[MAP_KEY].shape[1:]) != want:
                raise ConfigError(
                    f"batch[{MAP_KEY!r}]: expected shape (B, {', '.join(map(str, want))}), "
                    f"got {tuple(batch[MAP_KEY].shape)}"
                )
            parts.append(self.map_enc(batch[MAP_KEY]))
        return _Encoded(torch.cat(parts, -1), dyn, phi0, v0, vel0)

    def p_z_x(self, enc: _Encoded) -> torch.Tensor:
        """(B, Z) logits of the prior ``p(z | x)``."""
        return self.p_z(enc.x)

    def q_z_xy(self, enc: _Encoded, future: torch.Tensor, future_mask: torch.Tensor) -> torch.Tensor:
        """(B, Z) logits of the posterior ``q(z | x, y)``; future (B, G, 2) [m], mask (B, G)."""
        m = future_mask.float()[..., None]
        y = torch.cat([future / _FUTURE_SCALE_M * m, m], -1).reshape(future.shape[0], -1)
        return self.q_z(torch.cat([enc.x, self.future_enc(y)], -1))

    # ------------------------------------------------------------------------- decoder
    def p_u_xz(self, enc: _Encoded) -> ControlGaussians:
        """The Gaussians over controls for every ``z`` (all Z at once), per step.

        Unicycle rows: ``(a [m/s^2], omega [rad/s])``; single-integrator rows: velocity [m/s]
        (current velocity + the decoder's correction); static rows: meaningless.
        """
        cfg = self.config
        gi = self.dec_in_x(enc.x)[:, None] + self.dec_in_z.weight[None]  # (B, Z, 3H)
        h = torch.tanh(self.dec_h0_x(enc.x)[:, None] + self.dec_h0_z.weight[None])  # (B, Z, H)
        i_r, i_z, i_n = gi.chunk(3, -1)
        outs = []
        for _ in range(cfg.gamma):
            h_r, h_z, h_n = self.dec_hh(h).chunk(3, -1)
            r = torch.sigmoid(i_r + h_r)
            zg = torch.sigmoid(i_z + h_z)
            n = torch.tanh(i_n + r * h_n)
            h = (1.0 - zg) * n + zg * h
            outs.append(self.head(h))
        raw = torch.stack(outs, 2).reshape(*h.shape[:2], cfg.gamma, 2, 5)  # (B, Z, G, class, 5)
        cls = torch.clamp(enc.dynamics, max=SINGLE_INTEGRATOR)[:, None, None, None, None]
        p = torch.gather(raw, 3, cls.expand(-1, *raw.shape[1:3], 1, 5)).squeeze(3)
        single = (enc.dynamics == SINGLE_INTEGRATOR)[:, None, None, None]
        mean = p[..., :2] + torch.where(single, enc.vel0[:, None, None, :], torch.zeros_like(p[..., :2]))
        log_std = torch.clamp(p[..., 2:4], cfg.log_std_min, cfg.log_std_max)
        rho = _MAX_CORRELATION * torch.tanh(p[..., 4])
        return ControlGaussians(mean, log_std, rho)

    def p_y_xz(self, enc: _Encoded, u: ControlGaussians) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussians over positions for every ``z``: mean (B, Z, G, 2) [m], cov (B, Z, G, 2, 2) [m^2].

        Unicycle: linearised propagation (:func:`unicycle_gaussian`); single integrator:
        exact; static: ``N(0, static_std_m**2 I)``; moving kinds get ``position_noise_m``.
        """
        cfg, dt = self.config, self.config.frame_s
        cov_u = _control_cov(u.log_std, u.rho)
        m_uni, c_uni = unicycle_gaussian(enc.phi0[:, None], enc.v0[:, None], u.mean, cov_u, dt)
        m_single, c_single = single_gaussian(u.mean, cov_u, dt)
        eye = torch.eye(2, dtype=u.mean.dtype)
        d = enc.dynamics[:, None, None, None]
        mean = torch.where(d == UNICYCLE, m_uni, torch.where(d == SINGLE_INTEGRATOR, m_single, 0.0))
        d = d[..., None]
        cov = torch.where(
            d == UNICYCLE,
            c_uni + cfg.position_noise_m**2 * eye,
            torch.where(
                d == SINGLE_INTEGRATOR, c_single + cfg.position_noise_m**2 * eye, cfg.static_std_m**2 * eye
            ),
        )
        return mean, cov


def _dynamics_of(kind: torch.Tensor) -> torch.Tensor:
    return torch.tensor(KIND_DYNAMICS, dtype=torch.int64)[kind.argmax(-1)]


# ====================================================================================== loss


def elbo_loss(
    model: TrajectoryCVAE, batch: Mapping[str, torch.Tensor], kl_weight: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """Negative ELBO of a batch, averaged over its trainable rows (moving kinds, target known).

    Args:
        model: the predictor.
        batch: a :func:`batch_from_samples` batch with ``future`` and ``future_mask``.
        kl_weight: ``beta``.

    Returns:
        The loss (a scalar tensor, 0 without trainable rows) and its parts as floats:
        ``loss``, ``nll`` (``-E_q log p(y|x,z)`` summed over the known steps), ``kl``
        (``KL(q || p)``, >= 0), ``nll_gamma`` (NLL at ``gamma`` of the mixture under ``p``),
        ``kl_weight`` and ``rows``.
    """
    if "future" not in batch:
        raise ConfigError("batch: no 'future' (build it with batch_from_samples(..., gamma=...))")
    enc = model.encode(batch)
    log_p = torch.log_softmax(model.p_z_x(enc), -1)
    log_q = torch.log_softmax(model.q_z_xy(enc, batch["future"], batch["future_mask"]), -1)
    mean, cov = model.p_y_xz(enc, model.p_u_xz(enc))
    fmask = batch["future_mask"]
    ll_step = gaussian2_logpdf(batch["future"][:, None], mean, cov)  # (B, Z, G)
    ll = (ll_step * fmask[:, None].float()).sum(-1)  # (B, Z)
    q = log_q.exp()
    recon = (q * ll).sum(-1)
    kl = (q * (log_q - log_p)).sum(-1)
    rows = ((enc.dynamics != STATIC) & fmask[:, -1]).float()
    n = rows.sum().clamp(min=1.0)
    per_row = -(recon - kl_weight * kl)
    if model.config.marginal_weight > 0:
        # the exact mixture NLL -log sum_z p(z|x) p(y|x,z) (z is discrete): it rewards modes for
        # rare outcomes directly, where the ELBO alone lets the latent collapse onto one mode
        per_row = per_row + model.config.marginal_weight * -torch.logsumexp(log_p + ll, -1)
    loss = (per_row * rows).sum() / n
    with torch.no_grad():
        nll_gamma = -torch.logsumexp(log_p + ll_step[..., -1], -1)
        parts = {
            "loss": float(loss),
            "nll": float((-recon * rows).sum() / n),
            "kl": float((kl * rows).sum() / n),
            "nll_gamma": float((nll_gamma * rows).sum() / n),
            "kl_weight": float(kl_weight),
            "rows": int(rows.sum()),
        }
    return loss, parts


# ================================================================================== sampling


def _generator(generator: torch.Generator | int | None, default_seed: int) -> torch.Generator:
    if isinstance(generator, torch.Generator):
        return generator
    if generator is not None and (isinstance(generator, bool) or not isinstance(generator, int)):
        raise ConfigError(f"generator = {generator!r} (expected a torch.Generator or an int seed)")
    return torch.Generator().manual_seed(default_seed if generator is None else generator)


def _as_batch(batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    if all(isinstance(batch.get(k), torch.Tensor) for k in INPUT_KEYS) and "dynamics" in batch:
        return dict(batch)
    return batch_from_samples(batch)


@torch.no_grad()
def sample_paths(
    model: TrajectoryCVAE,
    batch: Mapping[str, Any],
    num_samples: int,
    generator: torch.Generator | int | None = None,
) -> torch.Tensor:
    """Futures drawn from ``p(y | x)``: ``z ~ p(z|x)``, controls ~ their Gaussian, integrated.

    One encoder and decoder pass for the whole batch (all ``Z`` decoder outputs at once); the
    samples only cost the draws and the integration.

    Args:
        model: the predictor.
        batch: sample arrays or a :func:`batch_from_samples` batch (B rows).
        num_samples: futures per row (>= 1).
        generator: a torch generator or an int seed (None: ``model.config.seed``).

    Returns:
        (B, num_samples, gamma, 2) float32 positions in each sample's local frame [m].
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ConfigError(f"num_samples = {num_samples!r} (must be an integer >= 1)")
    gen = _generator(generator, model.config.seed)
    b = _as_batch(batch)
    cfg, dt = model.config, model.config.frame_s
    enc = model.encode(b)
    B, G, S = enc.x.shape[0], cfg.gamma, num_samples
    out = torch.zeros(B, S, G, 2)
    if B == 0:
        return out
    u = model.p_u_xz(enc)
    z = torch.multinomial(torch.softmax(model.p_z_x(enc), -1), S, replacement=True, generator=gen)  # (B, S)
    eps = torch.randn(B, S, G, 2, generator=gen)
    noise = torch.randn(B, S, G, 2, generator=gen)
    idx = z[:, :, None, None].expand(B, S, G, 2)
    mean = torch.gather(u.mean, 1, idx)
    std = torch.exp(torch.gather(u.log_std, 1, idx))
    rho = torch.gather(u.rho, 1, z[:, :, None].expand(B, S, G))
    u0 = mean[..., 0] + std[..., 0] * eps[..., 0]
    u1 = mean[..., 1] + std[..., 1] * (rho * eps[..., 0] + torch.sqrt(1.0 - rho * rho) * eps[..., 1])
    controls = torch.stack([u0, u1], -1)
    for cls in (UNICYCLE, SINGLE_INTEGRATOR):
        rows = torch.nonzero(enc.dynamics == cls).reshape(-1)
        if rows.numel() == 0:
            continue
        if cls == UNICYCLE:
            pos = integrate_unicycle(enc.phi0[rows, None], enc.v0[rows, None], controls[rows], dt)
        else:
            pos = integrate_single(controls[rows], dt)
        out[rows] = pos + cfg.position_noise_m * noise[rows]
    static = torch.nonzero(enc.dynamics == STATIC).reshape(-1)
    if static.numel():
        out[static] = cfg.static_std_m * noise[static]
    return out


def sample_future(
    model: TrajectoryCVAE,
    batch: Mapping[str, Any],
    num_samples: int,
    generator: torch.Generator | int | None = None,
) -> torch.Tensor:
    """Positions at ``gamma`` drawn from ``p(y_gamma | x)``, for the OOD test.

    Args:
        model, batch, num_samples, generator: as in :func:`sample_paths`.

    Returns:
        (B, num_samples, 2) float32 displacements at ``gamma`` in each sample's local frame
        [m] (``.numpy()`` feeds :func:`~drarl_sumo.reasoning.ood.tail_probability`; map to the
        world with :func:`~drarl_sumo.reasoning.features.points_to_world`).
    """
    return sample_paths(model, batch, num_samples, generator)[:, :, -1, :]


@torch.no_grad()
def most_likely_future(model: TrajectoryCVAE, batch: Mapping[str, Any]) -> torch.Tensor:
    """The most-likely future: ``z = argmax p(z|x)``, mean controls, integrated.

    Returns:
        (B, gamma, 2) float32 positions in the local frame [m] (0 for static objects).
    """
    b = _as_batch(batch)
    enc = model.encode(b)
    if enc.x.shape[0] == 0:
        return torch.zeros(0, model.config.gamma, 2)
    mean, _ = model.p_y_xz(enc, model.p_u_xz(enc))
    z = model.p_z_x(enc).argmax(-1)
    return mean[torch.arange(mean.shape[0]), z]


# ================================================================================ evaluation


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@torch.no_grad()
def evaluate(
    model: TrajectoryCVAE,
    val: Mapping[str, Any],
    *,
    seed: int | None = None,
    chunk: int = 512,
    progress: bool = False,
) -> dict[str, Any]:
    """Held-out metrics of the predictor.

    Rows with a known target are scored; the headline numbers cover the moving kinds
    (vehicle, pedestrian, cyclist), ``per_kind`` every kind present (static objects included).
    ADE averages over the future steps that are known (the last is always known).

    Args:
        model: the predictor.
        val: sample arrays (with ``target``; ``frame`` etc. to find the intermediate steps)
            or a :func:`batch_from_samples` batch with ``future``.
        seed: sampling seed (default ``model.config.seed``).
        chunk: rows per forward pass.
        progress: show a tqdm bar.

    Returns:
        JSON-able dict: ``samples``, ``ade_best_of_20`` / ``fde_best_of_20`` (N =
        ``config.eval_best_of``; the key names the N), ``ade_most_likely``,
        ``fde_most_likely``, ``nll_gamma`` (linearised mixture, [nats, log 1/m^2]),
        ``kde_nll_gamma`` (KDE of ``eval_kde_samples`` samples), ``fde_constant_position``,
        ``fde_constant_velocity``, and ``per_kind`` holding the same per kind. Values are None
        where no row is scored.
    """
    from tqdm import tqdm

    from drarl_sumo.reasoning.ood import kde_logpdf

    cfg = model.config
    frame_step = model.features.frame_step if model.features is not None else None
    batch = dict(val) if "future" in val else batch_from_samples(val, gamma=cfg.gamma, frame_step=frame_step)
    scored = torch.nonzero(batch["future_mask"][:, -1]).reshape(-1)
    batch = _rows(batch, scored)
    gen = _generator(None, cfg.seed if seed is None else seed)
    N, M, dt = cfg.eval_best_of, cfg.eval_kde_samples, cfg.frame_s
    per_row: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("ade_n", "fde_n", "ade_ml", "fde_ml", "nll", "kde")
    }
    per_row.update(cp=[], cv=[])
    B = int(scored.numel())
    for lo in tqdm(range(0, B, chunk), desc="cvae eval", unit="chunk", disable=bar_disable(progress)):
        b = _rows(batch, torch.arange(lo, min(lo + chunk, B)))
        fut, fm = b["future"], b["future_mask"].float()
        paths = sample_paths(model, b, N, gen)  # (b, N, G, 2)
        err = torch.linalg.vector_norm(paths - fut[:, None], dim=-1)  # (b, N, G)
        per_row["ade_n"].append(((err * fm[:, None]).sum(-1) / fm.sum(-1)[:, None]).min(1).values)
        per_row["fde_n"].append(err[..., -1].min(1).values)
        ml = most_likely_future(model, b)
        err_ml = torch.linalg.vector_norm(ml - fut, dim=-1)
        per_row["ade_ml"].append((err_ml * fm).sum(-1) / fm.sum(-1))
        per_row["fde_ml"].append(err_ml[:, -1])
        enc = model.encode(b)
        mean, cov = model.p_y_xz(enc, model.p_u_xz(enc))
        log_p = torch.log_softmax(model.p_z_x(enc), -1)
        per_row["nll"].append(
            -torch.logsumexp(log_p + gaussian2_logpdf(fut[:, None, -1], mean[:, :, -1], cov[:, :, -1]), -1)
        )
        if M:
            s = sample_future(model, b, M, gen).double().numpy()
            per_row["kde"].append(torch.from_numpy(-kde_logpdf(s, fut[:, None, -1].double().numpy())[:, 0]))
        per_row["cp"].append(torch.linalg.vector_norm(fut[:, -1], dim=-1))
        cv = enc.vel0 * dt * cfg.gamma
        per_row["cv"].append(torch.linalg.vector_norm(fut[:, -1] - cv, dim=-1))
    names = {
        "ade_n": f"ade_best_of_{N}",
        "fde_n": f"fde_best_of_{N}",
        "ade_ml": "ade_most_likely",
        "fde_ml": "fde_most_likely",
        "nll": "nll_gamma",
        "kde": "kde_nll_gamma",
        "cp": "fde_constant_position",
        "cv": "fde_constant_velocity",
    }
    cols = {
        k: torch.cat(v).double() if v else torch.zeros(0, dtype=torch.float64) for k, v in per_row.items()
    }
    kind = batch["kind"].argmax(-1) if B else torch.zeros(0, dtype=torch.int64)

    def summary(sel: torch.Tensor) -> dict[str, Any]:
        n = int(sel.sum())
        out: dict[str, Any] = {"samples": n}
        for k, name in names.items():
            col = cols[k]
            out[name] = float(col[sel].mean()) if n and col.numel() == B else None
        return out

    moving = batch["dynamics"] != STATIC if B else torch.zeros(0, dtype=torch.bool)
    result = summary(moving)
    result["per_kind"] = {
        KINDS[k]: summary(kind == k) for k in range(len(KINDS)) if k != EGO_KIND and bool((kind == k).any())
    }
    return _nan_to_none(result)


# ================================================================================== training


def _payload(model: TrajectoryCVAE, metrics: dict[str, Any] | None) -> dict[str, Any]:
    return {
        "format": PREDICTOR_FORMAT,
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "config": model.config.to_json(),
        "features": None if model.features is None else model.features.to_json(),
        "metrics": json.loads(json.dumps(metrics)) if metrics is not None else None,
    }


def save_predictor(path: Path | str, model: TrajectoryCVAE, metrics: dict[str, Any] | None = None) -> Path:
    """Write a predictor file atomically (loads with ``torch.load(..., weights_only=True)``)."""
    buf = io.BytesIO()
    torch.save(_payload(model, metrics), buf)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, buf.getvalue())


def load_predictor(path: Path | str) -> TrajectoryCVAE:
    """The predictor saved by :func:`fit` / :func:`save_predictor`, in eval mode.

    The returned model's ``config`` and ``features`` are the saved ones; ``model.metrics``
    holds the saved held-out metrics (or None), ``model.calibration`` the tail calibration in
    ``calibration.json`` next to the file (or None).

    Raises:
        FileNotFoundError: no such file.
        ConfigError: the file is not a predictor of this format (named).
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise ConfigError(f"predictor {path}: cannot be read ({exc})") from None
    fmt = payload.get("format") if isinstance(payload, dict) else None
    if fmt != PREDICTOR_FORMAT:
        raise ConfigError(f"predictor {path}: format = {fmt!r} (expected {PREDICTOR_FORMAT!r})")
    features = None if payload["features"] is None else FeatureConfig.from_json(payload["features"])
    model = TrajectoryCVAE(CVAEConfig.from_json(payload["config"]), features)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ConfigError(f"predictor {path}: state_dict does not match its config ({exc})") from None
    model.metrics = payload.get("metrics")
    # the tail calibration fitted for this predictor (reasoning/tail.py), if any
    from drarl_sumo.reasoning.tail import CALIBRATION_FILE, TailCalibration

    sibling = path.parent / CALIBRATION_FILE
    model.calibration = TailCalibration.load(sibling) if sibling.is_file() else None
    return model.eval()


def _check_features(config: CVAEConfig, features: FeatureConfig) -> None:
    if features.gamma != config.gamma:
        raise ConfigError(f"CVAEConfig.gamma = {config.gamma} but FeatureConfig.gamma = {features.gamma}")
    if abs(features.frame_s - config.frame_s) > 1e-9:
        raise ConfigError(
            f"CVAEConfig.frame_s = {config.frame_s!r} s but FeatureConfig frame is {features.frame_s!r} s"
        )


def plot_loss_curve(rows: list[dict[str, Any]], out_png: Path) -> Path:
    """Train / validation loss, NLL and KL per epoch (and the KL weight) as a PNG."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for key, style in (("train_loss", "-"), ("val_loss", "--"), ("val_nll_gamma", ":")):
        ys = [np.nan if r.get(key) is None else r[key] for r in rows]
        a1.plot(ep, ys, style, label=key)
    a1.set_ylabel("nats per sample (symlog)")
    a1.set_yscale("symlog", linthresh=1.0)  # the first epochs can be 1000x the last ones
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(ep, [r["train_kl"] for r in rows], label="train KL(q||p)")
    a2.plot(ep, [r["kl_weight"] for r in rows], label="KL weight (end of epoch)")
    a2.set_xlabel("epoch")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    fig.suptitle("trajectory CVAE")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return write_bytes_atomic(out_png, buf.getvalue())


@torch.no_grad()
def _mean_parts(model: TrajectoryCVAE, batch: dict[str, torch.Tensor], kl_weight: float, chunk: int) -> dict:
    B = batch["past"].shape[0]
    total = dict.fromkeys(("loss", "nll", "kl", "nll_gamma"), 0.0)
    rows = 0
    for lo in range(0, B, chunk):
        _, parts = elbo_loss(model, _rows(batch, torch.arange(lo, min(lo + chunk, B))), kl_weight)
        for k in total:
            total[k] += parts[k] * parts["rows"]
        rows += parts["rows"]
    return {k: (v / rows if rows else None) for k, v in total.items()} | {"rows": rows}


def _train_epoch(
    model: TrajectoryCVAE,
    opt: torch.optim.Optimizer,
    train: dict[str, torch.Tensor],
    config: CVAEConfig,
    gen: torch.Generator,
    step: int,
) -> tuple[dict[str, float], int]:
    """One shuffled pass of Adam steps; returns the sample-weighted mean loss parts and the step count."""
    S = train["past"].shape[0]
    perm = torch.randperm(S, generator=gen)
    sums = {"loss": 0.0, "nll": 0.0, "kl": 0.0}
    for lo in range(0, S, config.batch_size):
        idx = perm[lo : lo + config.batch_size]
        loss, parts = elbo_loss(model, _rows(train, idx), kl_annealing(config, step))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        step += 1
        for k in sums:
            sums[k] += parts[k] * idx.numel() / S
    return sums, step


CHECKPOINT_FILE = "checkpoint.pt"


def _save_checkpoint(path, config, model, opt, sched, gen, rows, step, elapsed_s) -> None:
    buf = io.BytesIO()
    torch.save(
        {
            "config": config.to_json(),
            "model": model.state_dict(),
            "opt": opt.state_dict(),
            "sched": sched.state_dict(),
            "gen": gen.get_state(),
            "rows": json.dumps(rows),
            "step": step,
            "elapsed_s": elapsed_s,
        },
        buf,
    )
    write_bytes_atomic(path, buf.getvalue())


def _load_checkpoint(path, config, model, opt, sched, gen) -> tuple[list[dict[str, Any]], int, float]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ConfigError(f"checkpoint {path}: cannot be read ({exc}); delete it to start afresh") from None
    # the run length and the thread count may change between the parts of a run
    # settings added to the code after the checkpoint was written count at their defaults
    saved = CVAEConfig().to_json() | ck["config"]
    saved.update(epochs=config.epochs, torch_threads=config.torch_threads)
    now = config.to_json()
    if saved != now:
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise ConfigError(f"checkpoint {path} was trained with other settings ({diff}); use another --out")
    rows = json.loads(ck["rows"])
    if len(rows) > config.epochs:
        raise ConfigError(f"checkpoint {path} has {len(rows)} epochs, more than epochs = {config.epochs}")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["opt"])
    sched.load_state_dict(ck["sched"])
    gen.set_state(ck["gen"])
    return rows, int(ck["step"]), float(ck["elapsed_s"])


def fit(
    train: Mapping[str, Any],
    val: Mapping[str, Any],
    config: CVAEConfig | None = None,
    out_dir: Path | str = "runs/cvae",
    *,
    features: FeatureConfig | None = None,
    progress: bool = True,
    resume: bool = False,
) -> dict[str, Any]:
    """Train the predictor with Adam on the ELBO (KL annealed), save it, evaluate it on ``val``.

    Writes into ``out_dir``: ``predictor.pt`` (state_dict + configs + metrics, loads with
    ``weights_only=True``), ``config.json``, ``metrics.jsonl`` (one line per epoch, rewritten
    atomically), ``loss_curve.png`` and ``eval.json`` (the returned metrics). Sets torch to
    ``config.torch_threads`` threads. Same data, config and seed give the same weights (CPU).

    Args:
        train, val: sample arrays (e.g. ``HistoryDataset.train`` / ``.val``).
        config: model and training settings (default :class:`CVAEConfig`).
        out_dir: output folder (created).
        features: the feature settings of the samples (default :class:`FeatureConfig`); its
            ``gamma`` and frame must match ``config``; saved with the predictor.
        progress: show tqdm bars.
        resume: continue from ``out_dir/checkpoint.pt`` (written after every epoch: weights,
            optimiser, schedule, shuffling state, the epoch rows) if it exists. Its config
            may differ from ``config`` only in ``epochs`` (so a run can be extended) and
            ``torch_threads``; the result is the same as an uninterrupted run of
            ``config.epochs`` (with the same threads).

    Returns:
        The held-out metrics of :func:`evaluate` (plus ``train_seconds``).

    Raises:
        ConfigError: configs disagree, or no trainable sample (moving kind, target known).
    """
    from tqdm import tqdm

    config = CVAEConfig() if config is None else config
    features = FeatureConfig() if features is None else features
    _check_features(config, features)
    torch.set_num_threads(config.torch_threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr = batch_from_samples(train, gamma=config.gamma, frame_step=features.frame_step)
    va = batch_from_samples(val, gamma=config.gamma, frame_step=features.frame_step)
    keep = torch.nonzero((tr["dynamics"] != STATIC) & tr["future_mask"][:, -1]).reshape(-1)
    if keep.numel() == 0:
        raise ConfigError(
            f"train: no trainable sample (of {tr['past'].shape[0]}: moving kinds with a target)"
        )
    tr = _rows(tr, keep)
    write_text_atomic(
        out / "config.json", json.dumps({"cvae": config.to_json(), "features": features.to_json()}, indent=2)
    )
    model = TrajectoryCVAE(config, features)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=config.lr_decay)
    gen = torch.Generator().manual_seed(config.seed)
    rows: list[dict[str, Any]] = []
    step = 0
    done_s = 0.0
    ckpt_path = out / CHECKPOINT_FILE
    if resume and ckpt_path.exists():
        rows, step, done_s = _load_checkpoint(ckpt_path, config, model, opt, sched, gen)
    start = time.perf_counter() - done_s
    bar = tqdm(
        range(len(rows), config.epochs),
        desc="cvae",
        unit="epoch",
        disable=bar_disable(progress),
        initial=len(rows),
        total=config.epochs,
    )
    for epoch in bar:
        model.train()
        sums, step = _train_epoch(model, opt, tr, config, gen, step)
        sched.step()
        model.eval()
        beta = kl_annealing(config, step)
        vparts = _mean_parts(model, va, beta, 1024)
        row = {
            "epoch": epoch + 1,
            "step": step,
            "kl_weight": beta,
            "lr": opt.param_groups[0]["lr"],
            **{f"train_{k}": v for k, v in sums.items()},
            **{f"val_{k}": v for k, v in vparts.items()},
            "elapsed_s": time.perf_counter() - start,
        }
        rows.append(_nan_to_none(row))
        write_text_atomic(out / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
        _save_checkpoint(ckpt_path, config, model, opt, sched, gen, rows, step, row["elapsed_s"])
        bar.set_postfix(
            loss=f"{row['train_loss']:.3f}",
            val=str(None if row["val_loss"] is None else round(row["val_loss"], 3)),
        )
    train_s = time.perf_counter() - start
    model.eval()
    metrics = evaluate(model, va, progress=progress) | {"train_seconds": train_s}
    save_predictor(out / "predictor.pt", model, metrics)
    write_text_atomic(out / "eval.json", json.dumps(metrics, indent=2))
    plot_loss_curve(rows, out / "loss_curve.png")
    return metrics
