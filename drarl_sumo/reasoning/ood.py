"""The out-of-distribution score ``e`` of the reasoning module (paper §IV-C).

For an object ``i`` at frame ``t`` the trajectory predictor draws ``S`` positions where the
object should be ``gamma`` frames later. DRARL fits a kernel density estimate ``K`` to them
and asks how probable the real position ``q`` is under it (paper, "Similarity Measurement"):
``e = p(q in K)``; ``e < e_o`` flags the state as out of distribution (OOD). This module does
that for every (object, frame) pair of a case at once; it is pure numpy (no I/O, no torch).

The KDE (:func:`kde_logpdf`) is ``scipy.stats.gaussian_kde`` with equal weights: kernel
covariance = unbiased sample covariance * ``factor**2``, Scott's ``factor = S**(-1/6)`` in
2-D. A degenerate sample set (a stationary object: all samples equal, or on a line) has a
singular covariance, where scipy raises; here every eigenvalue of the kernel covariance is
raised to at least ``min_kernel_var_m2`` (default ``1e-4`` m^2, a kernel of 1 cm standard
deviation). Sets whose kernel eigenvalues are all above the floor (sample spread above about
3 cm at S = 1000) are untouched, so the density is scipy's to rounding.

The score (:func:`tail_probability`) is the tail probability

    e = P_{X ~ K}( K(X) < K(q) )  =  integral of K over {y : K(y) < K(q)},

the KDE mass where the density is lower than at the real position: 1 at the mode, 0 far
away, and for a single Gaussian exactly ``exp(-r**2 / 2)`` at Mahalanobis radius ``r``. It
is an integral of the KDE, estimated without bias down to far below the paper's
``e_o = 1e-4``; see :func:`tail_probability` for the estimator.

:func:`is_ood` applies the threshold, and :func:`flag_rates` turns the scores of held-out
*normal* history into the calibration table (fraction of pairs flagged per ``e_o``), so that
``e_o`` is chosen from data rather than from test cases.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from drarl_sumo.errors import ConfigError

#: The paper's OOD threshold on ``e``.
PAPER_E_O = 1e-4
#: The default threshold of :func:`is_ood` (the paper's; the reasoning's own default is
#: :data:`REASON_E_O`).
DEFAULT_E_O = PAPER_E_O
#: The reasoning's default OOD threshold on the raw ``e``: 1e-3, ten times the paper's 1e-4.
#: Chosen by the operating-point rule fixed before looking (``closest_to_targets``: the row whose
#: worst measured / target ratio is highest) on the seed-1 tuning sets, where it scored 0.789
#: against 0.747 for 1e-4, and confirmed on the seed-11 sets (README "The seed-11 table"): it
#: finds more rushers (the worst target) at the cost of some casual cases.
REASON_E_O = 1e-3
#: Thresholds of the default calibration table.
DEFAULT_THRESHOLDS = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 5e-2, 1e-1)
#: Floor [m^2] on every eigenvalue of the kernel covariance (1 cm kernel standard deviation).
MIN_KERNEL_VAR_M2 = 1e-4
#: Default number of density evaluations per pair in :func:`tail_probability`.
DEFAULT_N_DRAWS = 128

_LOG_2PI = math.log(2.0 * math.pi)
# Grid-guided proposal of tail_probability (see its docstring). Chosen on blob, two-mode,
# banana-shaped, heavy-tailed and single-kernel sample sets (S = 1000, 128 draws): finer
# grids cost time, coarser ones lose accuracy on heavy-tailed sets (wide boxes).
_GRID_CELLS = 24  # cells per axis of the density grid
_SUBCELLS = 4  # sub-cells per cell and axis of the piecewise log-linear proposal
_PLAIN_FRACTION = 0.25  # share of the draws taken from the KDE itself (defensive mixture)
_LEVEL_MARGIN = 1.0  # sub-cells whose model minimum is up to this much above log K(q) are kept
_LEVEL_DECAY = 4.0  # ... with their proposal mass damped by exp(-decay * excess)
_BOX_MIN_MARGIN = 3.0  # grid box margin beyond the samples [kernel standard deviations]
_BOX_MAX_MARGIN = 12.0
# Elements per block when evaluating the density at many points (keeps temporaries in cache).
_BLOCK_ELEMENTS = 1 << 18
# Pairs processed together by tail_probability (grid and sub-cell arrays stay in cache).
_PAIRS_PER_BLOCK = 16


# ----------------------------------------------------------------------------- the KDE


def _check_samples(samples: Any) -> np.ndarray:
    arr = np.asarray(samples, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[0] < 1 or arr.shape[1] < 2:
        raise ConfigError(f"samples: expected shape (B>=1, S>=2, 2), got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ConfigError(f"samples: non-finite value {arr[tuple(bad)]} at index {tuple(bad.tolist())}")
    return arr


def _check_points(points: Any, name: str, batch: int, ndim: int) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != ndim or arr.shape[0] != batch or arr.shape[-1] != 2:
        want = "(B, 2)" if ndim == 2 else "(B, M, 2)"
        raise ConfigError(f"{name}: expected shape {want} with B={batch}, got {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ConfigError(f"{name}: non-finite value {arr[tuple(bad)]} at index {tuple(bad.tolist())}")
    return arr


def bandwidth_factor(bw_method: str | float, n_samples: int) -> float:
    """The kernel scale factor of ``scipy.stats.gaussian_kde`` for 2-D data.

    Args:
        bw_method: ``"scott"`` (``n**(-1/6)``), ``"silverman"`` (``(n * (d + 2) / 4)**(-1/6)``,
            the same as Scott's in 2-D) or a positive number used as the factor itself.
        n_samples: number of samples ``n``.

    Returns:
        The factor; the kernel covariance is the sample covariance times its square.

    Raises:
        ConfigError: for an unknown method or a non-positive factor.
    """
    d = 2
    if isinstance(bw_method, str):
        if bw_method == "scott":
            return float(n_samples) ** (-1.0 / (d + 4))
        if bw_method == "silverman":
            return (n_samples * (d + 2) / 4.0) ** (-1.0 / (d + 4))
        raise ConfigError(f"bw_method: expected 'scott', 'silverman' or a number, got {bw_method!r}")
    if isinstance(bw_method, bool) or not isinstance(bw_method, (int, float, np.number)):
        raise ConfigError(f"bw_method: expected 'scott', 'silverman' or a number, got {bw_method!r}")
    factor = float(bw_method)
    if not (math.isfinite(factor) and factor > 0):
        raise ConfigError(f"bw_method: a numeric factor must be positive and finite, got {bw_method!r}")
    return factor


def kernel_covariance(
    samples: Any, bw_method: str | float = "scott", min_kernel_var_m2: float = MIN_KERNEL_VAR_M2
) -> np.ndarray:
    """The kernel covariance of the KDE of each sample set, with the degenerate-set floor.

    Args:
        samples: ``(B, S, 2)`` sample positions [m].
        bw_method: see :func:`bandwidth_factor`.
        min_kernel_var_m2: floor [m^2] on both eigenvalues; ``0`` disables it (a degenerate
            set then has a singular kernel and its density is not finite).

    Returns:
        ``(B, 2, 2)`` kernel covariances [m^2]: ``np.cov(samples[b].T) * factor**2`` wherever
        both eigenvalues are at least the floor, else that matrix with its eigenvalues
        raised to the floor.
    """
    x = _check_samples(samples)
    if not (math.isfinite(min_kernel_var_m2) and min_kernel_var_m2 >= 0):
        raise ConfigError(f"min_kernel_var_m2: expected a finite value >= 0, got {min_kernel_var_m2!r}")
    return _kernel_covariance(x, bandwidth_factor(bw_method, x.shape[1]), min_kernel_var_m2)


def _kernel_covariance(x: np.ndarray, factor: float, floor: float | np.ndarray) -> np.ndarray:
    n = x.shape[1]
    centred = x - x.mean(axis=1, keepdims=True)
    cov = np.matmul(centred.transpose(0, 2, 1), centred) / (n - 1) * factor**2
    evals, evecs = np.linalg.eigh(cov)
    floor = np.broadcast_to(np.asarray(floor, dtype=np.float64), (x.shape[0],))
    low = evals[:, 0] < floor
    if low.any():
        clipped = np.maximum(evals[low], floor[low][:, None])
        cov[low] = np.einsum("bij,bj,bkj->bik", evecs[low], clipped, evecs[low])
    return cov


class _Whitening:
    """The affine map ``y = L^-1 (x - mean)`` under which every kernel is ``N(0, I)``.

    ``L`` is the lower Cholesky factor of the kernel covariance. Densities transform as
    ``log K(x) = log k(y) - log det L``, where ``k`` is the KDE of the whitened samples; the
    tail probability ``e`` is invariant, so :func:`tail_probability` works in ``y``.
    """

    def __init__(self, x: np.ndarray, bw_method: str | float, floor: float | np.ndarray) -> None:
        if not np.all(np.isfinite(floor) & (np.asarray(floor) >= 0)):
            raise ConfigError(f"min_kernel_var_m2: expected a finite value >= 0, got {floor!r}")
        cov = _kernel_covariance(x, bandwidth_factor(bw_method, x.shape[1]), floor)
        a = cov[:, 0, 0]
        l00 = np.sqrt(a)
        l10 = cov[:, 1, 0] / l00
        l11 = np.sqrt(np.maximum(cov[:, 1, 1] - l10**2, 0.0))
        with np.errstate(divide="ignore"):
            self.log_det = np.log(l00) + np.log(l11)
        self.mean = x.mean(axis=1)
        self._l00, self._l10, self._l11 = l00, l10, l11

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Whiten ``(B, ..., 2)`` points (broadcast over the middle axes)."""
        shape = (-1,) + (1,) * (x.ndim - 2)
        d = x - self.mean.reshape((*shape, 2))
        y0 = d[..., 0] / self._l00.reshape(shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            y1 = (d[..., 1] - self._l10.reshape(shape) * y0) / self._l11.reshape(shape)
        return np.stack([y0, y1], axis=-1)


def _log_k(y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Exact float64 log density of the whitened KDE: ``(B, M, 2)``, ``(B, S, 2)`` -> ``(B, M)``.

    ``k(y) = 1/S * sum_j N(y; u_j, I)``; squared distances are formed from differences (no
    expansion), so the result is as accurate as scipy's.
    """
    b, m, _ = y.shape
    s = u.shape[1]
    out = np.empty((b, m))
    step = max(1, _BLOCK_ELEMENTS // max(1, b * s))
    for m0 in range(0, m, step):
        yy = y[:, m0 : m0 + step]
        d2 = (yy[:, :, None, 0] - u[:, None, :, 0]) ** 2
        d2 += (yy[:, :, None, 1] - u[:, None, :, 1]) ** 2
        d2 *= -0.5
        top = d2.max(axis=2, keepdims=True)
        top = np.where(np.isfinite(top), top, 0.0)
        d2 -= top
        # Terms below e^-700 of the largest change nothing; clamping avoids slow subnormals.
        np.maximum(d2, -700.0, out=d2)
        out[:, m0 : m0 + step] = np.log(np.exp(d2).sum(axis=2)) + top[..., 0]
    return out - math.log(s) - _LOG_2PI


def kde_logpdf(
    samples: Any,
    points: Any,
    bw_method: str | float = "scott",
    min_kernel_var_m2: float = MIN_KERNEL_VAR_M2,
) -> np.ndarray:
    """Log density of the Gaussian KDE of each sample set at its own query points.

    Same definition as ``scipy.stats.gaussian_kde(samples[b].T, bw_method).logpdf(points[b].T)``
    (equal weights; kernel covariance = unbiased sample covariance * factor**2), batched over
    the B sets, plus the covariance floor of :func:`kernel_covariance` for degenerate sets.

    Args:
        samples: ``(B, S, 2)`` predicted positions [m], ``S >= 2``.
        points: ``(B, M, 2)`` query positions [m].
        bw_method: ``"scott"`` (default), ``"silverman"`` or a numeric factor.
        min_kernel_var_m2: eigenvalue floor [m^2] of the kernel covariance.

    Returns:
        ``(B, M)`` log densities [log(1/m^2)]; finite for every input set when the floor is
        positive.

    Raises:
        ConfigError: on a wrong shape, a non-finite value or a bad ``bw_method``.
    """
    x = _check_samples(samples)
    p = _check_points(points, "points", x.shape[0], ndim=3)
    w = _Whitening(x, bw_method, min_kernel_var_m2)
    with np.errstate(invalid="ignore"):
        return _log_k(w.apply(p), w.apply(x)) - w.log_det[:, None]


# ------------------------------------------------------------------ the tail probability


def _log_expm1_ratio(t: np.ndarray) -> np.ndarray:
    """``log((exp(t) - 1) / t)``, stable for every real ``t`` (``0`` at ``t = 0``)."""
    a = np.abs(t)
    small = a < 1e-6
    safe = np.where(small, 1.0, a)
    # For t > 0: t + log((1 - e^-t) / t); for t < 0 the same with |t| minus |t|.
    big = np.log(-np.expm1(-safe) / safe) + np.where(t > 0, safe, 0.0)
    return np.where(small, 0.5 * t, big)


def _truncated_exponential(g: np.ndarray, width: np.ndarray, uniform: np.ndarray) -> np.ndarray:
    """Offsets in ``[0, width]`` with density proportional to ``exp(g * s)`` (inverse CDF)."""
    gw = g * width
    safe = np.where(np.abs(gw) < 1e-9, 1.0, g)
    with np.errstate(over="ignore", invalid="ignore"):
        rising = width + np.log1p((1.0 - uniform) * np.expm1(-np.abs(gw))) / safe
        falling = np.log1p(uniform * np.expm1(-np.abs(gw))) / safe
    s = np.where(gw > 0, rising, falling)
    s = np.where(np.abs(gw) < 1e-9, uniform * width, s)
    # Strictly inside, so that locating the draw again finds the same sub-cell.
    return np.clip(s, 0.0, width * (1.0 - 1e-9))


def _gauss_rows(nodes: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-scaled ``exp(-(nodes_a - centres_j)**2 / 2)`` for ``(B, K)`` nodes, ``(B, S)`` centres.

    Returns float32 factors ``exp(x_aj - top_a)`` and the float64 row maxima ``top_a`` of the
    exponents ``x_aj``. The exponent ``n c - n**2 / 2 - c**2 / 2`` is one product of
    augmented vectors; scaled exponents are clamped at -43, so a product of two factors is
    never a (slow) float32 subnormal. The clamp only raises kernels more than 9 widths away
    along one axis, which matters nowhere near the level set.
    """
    ones_k = np.ones_like(nodes)
    ones_s = np.ones_like(centres)
    left = np.stack([nodes, -0.5 * nodes**2, ones_k], axis=-1).astype(np.float32)  # (B, K, 3)
    right = np.stack([centres, ones_s, -0.5 * centres**2], axis=1).astype(np.float32)  # (B, 3, S)
    out = np.matmul(left, right)
    top = out.max(axis=2, keepdims=True)
    out -= top
    np.maximum(out, -43.0, out=out)
    return np.exp(out, out=out), top[..., 0].astype(np.float64)


class _GridModel:
    """The KDE on a grid of nodes, interpolated into a piecewise log-linear density model.

    The box spans the whitened samples plus a margin ``m`` chosen so that ``k < k(q)``
    everywhere outside it (a point outside is at least ``m`` from every sample in one
    coordinate, so ``k <= exp(-m**2 / 2) / (2 pi)``). ``k`` is evaluated at the ``(G+1)**2``
    grid nodes, all kernels, with one matrix product per pair (the kernel is separable). The
    model interpolates ``phi = log k + |y|**2 / 2`` bilinearly: ``phi`` is a log-sum-exp of
    linear functions, nearly linear where one kernel dominates, so the model is exact for a
    single kernel. Each cell is split into ``R x R`` sub-cells with a log-linear density.
    """

    def __init__(self, ut: np.ndarray, log_level: np.ndarray) -> None:
        s = ut.shape[2]  # whitened samples, coordinate-major (B, 2, S)
        g, r = _GRID_CELLS, _SUBCELLS
        self.g, self.r, self.n, self.n_samples = g, r, g * r, s
        m_needed = np.sqrt(np.maximum(2.0 * (-_LOG_2PI - log_level), 0.0))
        margin = np.clip(m_needed + 0.25, _BOX_MIN_MARGIN, _BOX_MAX_MARGIN)
        self.lo = ut.min(axis=2) - margin[:, None]  # (B, 2)
        self.hi = ut.max(axis=2) + margin[:, None]
        self.cell = (self.hi - self.lo) / g  # (B, 2)
        self.sub = self.cell / r
        nodes = self.lo[:, None, :] + np.arange(g + 1)[None, :, None] * self.cell[:, None, :]
        ex, top_x = _gauss_rows(nodes[..., 0], ut[:, 0])  # (B, G+1, S)
        ey, top_y = _gauss_rows(nodes[..., 1], ut[:, 1])
        dens = np.matmul(ex, ey.transpose(0, 2, 1))  # (B, G+1, G+1), scaled
        log_k = np.log(dens).astype(np.float64) + top_x[:, :, None] + top_y[:, None, :]
        log_k -= math.log(s) + _LOG_2PI
        self.phi = log_k + 0.5 * (nodes[:, :, None, 0] ** 2 + nodes[:, None, :, 1] ** 2)

    def at(self, ix: np.ndarray, iy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model ``(log k, d/dx, d/dy)`` at the centres of sub-cells ``(B, K)`` ``(ix, iy)``."""
        b = self.phi.shape[0]
        r = self.r
        ci, cj = ix // r, iy // r
        tx = (ix % r + 0.5) / r
        ty = (iy % r + 0.5) / r
        flat = self.phi.reshape(b, -1)
        w = self.g + 1

        def corner(di: int, dj: int) -> np.ndarray:
            return np.take_along_axis(flat, (ci + di) * w + cj + dj, axis=1)

        p00, p10, p01, p11 = corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1)
        cx = self.lo[:, 0:1] + (ix + 0.5) * self.sub[:, 0:1]
        cy = self.lo[:, 1:2] + (iy + 0.5) * self.sub[:, 1:2]
        level = (1 - tx) * (1 - ty) * p00 + tx * (1 - ty) * p10 + (1 - tx) * ty * p01 + tx * ty * p11
        level -= 0.5 * (cx**2 + cy**2)
        gx = ((1 - ty) * (p10 - p00) + ty * (p11 - p01)) / self.cell[:, 0:1] - cx
        gy = ((1 - tx) * (p01 - p00) + tx * (p11 - p10)) / self.cell[:, 1:2] - cy
        return level, gx, gy

    def all_subcells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model ``(log k, d/dx, d/dy)`` at every sub-cell centre, each ``(B, GR, GR)``.

        Bilinear interpolation is linear in the node values, so it is two small matrix
        products per pair: ``Wx @ phi @ Wy.T`` (and the derivative matrices for gradients).
        """
        g, r, n = self.g, self.r, self.n
        idx = np.arange(n)
        t = (idx % r + 0.5) / r
        interp = np.zeros((n, g + 1))
        interp[idx, idx // r] = 1 - t
        interp[idx, idx // r + 1] = t
        deriv = np.zeros((n, g + 1))
        deriv[idx, idx // r] = -1.0
        deriv[idx, idx // r + 1] = 1.0
        # float32 is ample for a proposal (|phi| < ~1e3, so ~1e-4 absolute).
        phi = self.phi.astype(np.float32)
        interp = interp.astype(np.float32)
        deriv = deriv.astype(np.float32)
        left = interp @ phi  # (B, n, G+1): interpolated along x
        level = left @ interp.T
        gy = left @ deriv.T
        gy /= self.cell[:, 1, None, None].astype(np.float32)
        gx = (deriv @ phi) @ interp.T
        gx /= self.cell[:, 0, None, None].astype(np.float32)
        cx = (self.lo[:, 0, None] + (idx + 0.5)[None, :] * self.sub[:, 0, None]).astype(np.float32)
        cy = (self.lo[:, 1, None] + (idx + 0.5)[None, :] * self.sub[:, 1, None]).astype(np.float32)
        level -= 0.5 * cx[:, :, None] ** 2
        level -= 0.5 * cy[:, None, :] ** 2
        gx -= cx[:, :, None]
        gy -= cy[:, None, :]
        return level, gx, gy


def _log_k_at_draws(y: np.ndarray, ut: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Log whitened KDE of kernels ``ut (B, 2, S)`` at draws ``y (B, N, 2)``, in float32.

    ``shift`` must be close to the largest exponent ``-|y - u_j|**2 / 2`` (for a draw from
    kernel ``j`` its own exponent; for a grid draw the model's value), so the float32 sum
    neither overflows nor underflows. Accuracy ~1e-4 in log k: enough to compare with the
    level and to weight a draw.
    """
    b, n, _ = y.shape
    s = ut.shape[2]
    # exponent_ij = y.u - |y|^2/2 - |u|^2/2 - shift as one product of augmented vectors.
    ya = np.concatenate([y, (-0.5 * (y * y).sum(-1) - shift)[..., None], np.ones((b, n, 1))], axis=-1)
    ua = np.concatenate([ut, np.ones((b, 1, s)), -0.5 * (ut * ut).sum(1, keepdims=True)], axis=1)
    ya = ya.astype(np.float32)
    ua = ua.astype(np.float32)  # (B, 4, S)
    total = np.empty((b, n))
    block = np.empty((n, s), dtype=np.float32)
    with np.errstate(over="ignore"):
        for i in range(b):
            np.matmul(ya[i], ua[i], out=block)  # (N, S) exponents
            # Terms below e^-80 of the largest are negligible; clamping them avoids float32
            # subnormals, which are many times slower to compute with.
            np.maximum(block, -80.0, out=block)
            np.exp(block, out=block)
            total[i] = block.sum(axis=1)
    with np.errstate(divide="ignore"):
        return np.log(total) + shift - math.log(s) - _LOG_2PI


def tail_probability(
    samples: Any,
    real: Any,
    *,
    rng: np.random.Generator | int = 0,
    bw_method: str | float = "scott",
    min_kernel_var_m2: float = MIN_KERNEL_VAR_M2,
    n_draws: int = DEFAULT_N_DRAWS,
) -> np.ndarray:
    """The OOD score ``e`` of every (object, frame) pair: KDE mass below the real density.

    ``e_b = P_{X ~ K_b}(K_b(X) < K_b(q_b))`` with ``K_b`` the KDE of ``samples[b]`` (see
    :func:`kde_logpdf`) and ``q_b = real[b]``. Work is batched over the B pairs.

    Estimator (unbiased; all in the whitened frame, where every kernel is ``N(0, I)``):

    1. The level ``k(q)`` is computed exactly (float64, all S kernels).
    2. A box around the samples is chosen with a margin ``m`` (3 to 12 kernel widths) such
       that ``k < k(q)`` everywhere outside it; the KDE mass outside is added in closed form
       (per-kernel Gaussian tails): a correction of ~1e-5 to 1e-3 of ``e`` for spread-out
       samples, up to ~20 % of it for a single tight cluster.
    3. Inside the box, ``integral of k * 1[k < k(q)]`` is estimated by importance sampling
       from a mixture, with balance-heuristic weights ``k / (n_a k + n_b q_grid)`` that make
       the sum unbiased whatever the proposal: (a) ``n_draws / 4`` draws from the KDE itself
       (pick a sample, add kernel noise), which keep the estimate unbiased where the grid
       model is wrong, and (b) the rest from a grid-guided proposal: the KDE evaluated on a
       25 x 25 node grid (all S kernels, two small matrix products per pair), interpolated
       into a piecewise log-linear model on 96 x 96 sub-cells, restricted to the sub-cells
       where the model is below the level (plus a damped margin of 1 in log density). The
       KDE is evaluated at every draw (float32, all S kernels, ~1e-4 relative); a draw counts
       when ``k < k(q)``.
    4. The result is capped by the bound ``e <= 2 pi S k(q)`` (a draw from kernel ``j`` has
       ``k >= N_j / S``, so it can only be below the level outside the radius where
       ``N_j / S = k(q)``) and clipped to ``[0, 1]``.

    Resolution and bias: unlike plain Monte Carlo there is no floor at ``1 / n_draws``; the
    relative error depends on how well the grid model matches the KDE near its level set,
    not on ``e``. Measured with the default 128 draws (S = 1000), ratio to the exact value,
    mean and relative standard deviation per pair over 200 seeds: a single Gaussian kernel
    1.000 / 6 % at ``e = 1e-3``, 0.996 / 7 % at 1e-4, 0.999 / 7 % at 1e-6; the KDE of 1000
    Gaussian samples (reference: 8e5-draw conditioned Monte Carlo, +-2 %) 1.03 / 8 %,
    1.01 / 10 %, 1.02 / 11 %; two-mode, banana-shaped, correlated and heavy-tailed sets
    0.93-1.03 / 4-23 % from ``e ~ 0.9`` down to 1e-17. The only bias is the float32 rounding
    of draw densities (~1e-4 relative). The noise shrinks as ``1 / sqrt(n_draws)``. Below
    ~1e-25 it grows (~40 % at 1e-32), and once the real point is more than ~12 kernel
    widths beyond the samples (``e`` below ~1e-30) the box margin is capped and the value is
    an upper bound. Deterministic for a given ``rng``; monotone in the distance of the real
    point up to the noise. Cost: about 0.22 s for B = 400, S = 1000 on one core.

    Args:
        samples: ``(B, S, 2)`` predicted positions at ``t + gamma`` [m], ``S >= 2``.
        real: ``(B, 2)`` real positions at ``t + gamma`` [m].
        rng: numpy Generator or integer seed of the draws.
        bw_method: see :func:`bandwidth_factor`.
        min_kernel_var_m2: eigenvalue floor [m^2] of the kernel covariance (must be > 0): one
            value, or ``(B,)`` values (one per pair, e.g. per object kind).
        n_draws: density evaluations per pair (>= 8); cost is ``n_draws * S`` kernels.

    Returns:
        ``(B,)`` float64 scores in ``[0, 1]``.

    Raises:
        ConfigError: on a wrong shape, a non-finite value or a bad parameter.
    """
    x = _check_samples(samples)
    b, s, _ = x.shape
    q = _check_points(real, "real", b, ndim=2)
    floor = np.asarray(min_kernel_var_m2, dtype=np.float64)
    if floor.shape not in ((), (b,)) or not np.all(np.isfinite(floor) & (floor > 0)):
        raise ConfigError(
            f"min_kernel_var_m2: expected a finite value > 0 (or one per pair), got {min_kernel_var_m2!r}"
        )
    if isinstance(n_draws, bool) or not isinstance(n_draws, (int, np.integer)) or n_draws < 8:
        raise ConfigError(f"n_draws: expected an integer >= 8, got {n_draws!r}")
    gen = _generator(rng)
    n_a = max(1, round(n_draws * _PLAIN_FRACTION))
    n_b = int(n_draws) - n_a
    # All random numbers first, so the result does not depend on the block size.
    pick_a = gen.integers(0, s, size=(b, n_a))
    noise_a = gen.standard_normal((b, n_a, 2))
    uni_b = gen.random((b, n_b, 3))

    w = _Whitening(x, bw_method, min_kernel_var_m2)
    u = w.apply(x)
    level = _log_k(w.apply(q)[:, None, :], u)[:, 0]  # (B,) log k(q)
    e = np.empty(b)
    for b0 in range(0, b, _PAIRS_PER_BLOCK):
        blk = slice(b0, b0 + _PAIRS_PER_BLOCK)
        e[blk] = _tail_block(u[blk], level[blk], pick_a[blk], noise_a[blk], uni_b[blk])
    bound = 2.0 * math.pi * s * np.exp(level)
    return np.clip(np.minimum(e, bound), 0.0, 1.0)


def _tail_block(
    u: np.ndarray, level: np.ndarray, pick_a: np.ndarray, noise_a: np.ndarray, uni_b: np.ndarray
) -> np.ndarray:
    """Steps 2-3 of :func:`tail_probability` for a block of pairs (whitened frame)."""
    n_a, n_b = pick_a.shape[1], uni_b.shape[1]
    ut = np.ascontiguousarray(u.transpose(0, 2, 1))  # (b, 2, S): contiguous rows per axis
    grid = _GridModel(ut, level)
    e_out = _mass_outside(ut, grid.lo, grid.hi)

    # (b) draws from the grid-guided proposal; the model's value is their float32 shift.
    prob, has_b = _subcell_probabilities(grid, level)
    with np.errstate(divide="ignore"):
        log_prob = np.log(prob)
    y_b, shift_b = _draw_from_grid(grid, prob, uni_b)
    # (a) draws from the KDE itself: their own kernel's exponent is the float32 shift.
    y_a = np.take_along_axis(u, pick_a[..., None], axis=1) + noise_a
    shift_a = -0.5 * (noise_a**2).sum(-1)

    y = np.concatenate([y_a, y_b], axis=1)
    shift = np.concatenate([shift_a, np.clip(shift_b, -700.0, 700.0)], axis=1)
    log_k_y = _log_k_at_draws(y, ut, shift)
    log_q_y, inside = _log_proposal(grid, log_prob, y)
    log_q_y[~has_b] = -np.inf
    n_b_eff = np.where(has_b, n_b, 1)[:, None]
    # Balance heuristic: every draw, whichever proposal it came from, is weighted by
    # k / (n_a k + n_b q), which makes the sum unbiased for the integral of k * 1[k < level].
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        denom = np.logaddexp(math.log(n_a) + log_k_y, np.log(n_b_eff) + log_q_y)
        term = np.exp(log_k_y - denom)
    hit = inside & (log_k_y < level[:, None])
    hit[:, n_a:] &= has_b[:, None]
    return np.where(hit, term, 0.0).sum(axis=1) + e_out


def _subcell_probabilities(grid: _GridModel, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proposal probability of each sub-cell ``(B, n*n)`` (float32), and whether any is kept.

    A sub-cell's mass is the model's ``min(k, k(q))`` at its centre, kept only if the model's
    minimum over the sub-cell is below ``level + margin`` and damped by the excess; pairs
    with no kept sub-cell (the model is above the level everywhere) get a uniform dummy.
    """
    b = level.shape[0]
    sub_level, gx, gy = grid.all_subcells()  # (b, n, n)
    lev = level.astype(np.float32)[:, None, None]
    excess = np.abs(gx, out=gx)
    excess *= (0.5 * grid.sub[:, 0]).astype(np.float32)[:, None, None]
    spread_y = np.abs(gy, out=gy)
    spread_y *= (0.5 * grid.sub[:, 1]).astype(np.float32)[:, None, None]
    excess += spread_y
    np.subtract(sub_level, excess, out=excess)
    excess -= lev  # the model's minimum over the sub-cell minus the level
    log_mass = np.minimum(sub_level, lev, out=sub_level)
    penalty = np.maximum(excess, 0.0, out=spread_y)
    penalty *= _LEVEL_DECAY
    log_mass -= penalty
    log_mass[excess >= _LEVEL_MARGIN] = -np.inf
    log_mass = log_mass.reshape(b, -1)  # + log(sub-cell area): the same for every sub-cell
    top = log_mass.max(axis=1)
    has_b = np.isfinite(top)
    log_mass -= np.where(has_b, top, 0.0)[:, None]
    prob = np.exp(log_mass, out=log_mass)
    prob[~has_b] = 1.0
    prob /= prob.sum(axis=1, keepdims=True)
    return prob, has_b


def _draw_from_grid(grid: _GridModel, prob: np.ndarray, uniform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draws ``(B, N, 2)`` from the sub-cell proposal and the model's log-sum at each.

    ``uniform (B, N, 3)``: one number picks the sub-cell (inverse CDF), two place the draw
    inside it with the sub-cell's log-linear density.
    """
    b, n_draw = uniform.shape[:2]
    n = grid.n
    cdf = np.cumsum(prob.astype(np.float64), axis=1)
    cdf[:, -1] = 1.0
    # Batched inverse CDF: offset each row by its index so one sorted search serves all rows.
    offsets = np.arange(b, dtype=np.float64)[:, None]
    k = np.searchsorted((cdf + offsets).ravel(), (uniform[..., 0] + offsets).ravel(), side="right")
    k = np.minimum(k.reshape(b, n_draw) - np.arange(b)[:, None] * (n * n), n * n - 1)
    ix, iy = k // n, k % n
    level, gx, gy = grid.at(ix, iy)
    sub_x = np.broadcast_to(grid.sub[:, 0:1], gx.shape)
    sub_y = np.broadcast_to(grid.sub[:, 1:2], gy.shape)
    sx = _truncated_exponential(gx, sub_x, uniform[..., 1])
    sy = _truncated_exponential(gy, sub_y, uniform[..., 2])
    y = np.stack([grid.lo[:, 0:1] + ix * sub_x + sx, grid.lo[:, 1:2] + iy * sub_y + sy], axis=-1)
    model = level + gx * (sx - 0.5 * sub_x) + gy * (sy - 0.5 * sub_y)
    return y, model + math.log(grid.n_samples) + _LOG_2PI


def _log_proposal(grid: _GridModel, log_prob: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log density of the grid proposal at ``y (B, N, 2)`` and whether ``y`` is in the box."""
    n = grid.n
    fx = (y[..., 0] - grid.lo[:, 0:1]) / grid.sub[:, 0:1]
    fy = (y[..., 1] - grid.lo[:, 1:2]) / grid.sub[:, 1:2]
    inside = (fx >= 0) & (fx < n) & (fy >= 0) & (fy < n)
    ix = np.clip(np.floor(fx), 0, n - 1).astype(np.int64)
    iy = np.clip(np.floor(fy), 0, n - 1).astype(np.int64)
    _, gx, gy = grid.at(ix, iy)
    ox = (fx - ix) * grid.sub[:, 0:1]
    oy = (fy - iy) * grid.sub[:, 1:2]
    log_norm = (
        np.log(grid.sub[:, 0:1] * grid.sub[:, 1:2])
        + _log_expm1_ratio(gx * grid.sub[:, 0:1])
        + _log_expm1_ratio(gy * grid.sub[:, 1:2])
    )
    log_q = np.take_along_axis(log_prob, ix * n + iy, axis=1) + gx * ox + gy * oy - log_norm
    return np.where(inside, log_q, -np.inf), inside


def _mass_outside(ut: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """KDE mass outside the box ``[lo, hi]`` of kernels at ``ut (B, 2, S)`` (whitened): ``(B,)``.

    Every kernel centre is at least the box margin (>= 3) inside, so each 1-D tail is
    ``Phi(-t)`` with ``t >= 3``, taken from its asymptotic series (relative error < 1 % at
    ``t = 3``, < 3e-4 at ``t = 5``). The mass is a correction of at most ~20 % of ``e`` (a
    single tight cluster; ~1e-5 to 1e-3 for spread-out samples, whose level set lies well
    inside the margin), so the series costs < 0.2 % of ``e``: far below the estimator's noise.
    """
    tails_x = _normal_tail(ut[:, 0] - lo[:, 0, None]) + _normal_tail(hi[:, 0, None] - ut[:, 0])
    tails_y = _normal_tail(ut[:, 1] - lo[:, 1, None]) + _normal_tail(hi[:, 1, None] - ut[:, 1])
    return (tails_x + tails_y - tails_x * tails_y).mean(axis=1)


def _normal_tail(t: np.ndarray) -> np.ndarray:
    """``P(Z > t)`` for ``t >= 3``: ``phi(t) / t * (1 - 1/t^2 + 3/t^4 - 15/t^6)``."""
    inv2 = 1.0 / (t * t)
    series = 1.0 - inv2 * (1.0 - inv2 * (3.0 - 15.0 * inv2))
    return np.exp(np.maximum(-0.5 * t * t, -700.0)) / (t * math.sqrt(2.0 * math.pi)) * series


def _generator(rng: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise ConfigError(f"rng: expected a numpy Generator or an integer seed, got {rng!r}")


# ------------------------------------------------------------------ threshold and calibration


def _check_threshold(e_o: Any) -> float:
    if isinstance(e_o, bool) or not isinstance(e_o, (int, float, np.number)):
        raise ConfigError(f"e_o: expected a number in (0, 1], got {e_o!r}")
    value = float(e_o)
    if not (0.0 < value <= 1.0):
        raise ConfigError(f"e_o: expected a number in (0, 1], got {e_o!r}")
    return value


def is_ood(e: Any, e_o: float = DEFAULT_E_O) -> np.ndarray:
    """Whether each score is out of distribution: ``e < e_o`` (paper §IV-C).

    Args:
        e: scores of any shape, from :func:`tail_probability`.
        e_o: threshold in ``(0, 1]``; the paper's ``1e-4`` by default. Choose it from the
            calibration table of :func:`flag_rates` on held-out normal history.

    Returns:
        Boolean array of the shape of ``e``.
    """
    threshold = _check_threshold(e_o)
    return np.asarray(e, dtype=np.float64) < threshold


def flag_rates(e_values: Any, thresholds: Iterable[float] = DEFAULT_THRESHOLDS) -> dict[str, Any]:
    """The calibration table: fraction of (object, frame) pairs flagged OOD per threshold.

    Run it on the scores of held-out *normal* history (pairs where nothing unusual
    happened): the rate at ``e_o`` is the false-alarm rate of that threshold, so ``e_o`` can
    be set to the largest value whose rate is acceptable.

    Args:
        e_values: scores of any shape (flattened), all finite.
        thresholds: the ``e_o`` values to tabulate, each in ``(0, 1]``.

    Returns:
        JSON-able ``{"n_pairs": int, "table": [{"e_o": float, "n_flagged": int,
        "rate": float}, ...]}`` in ascending ``e_o``; a pair counts as flagged when
        ``e < e_o``, as in :func:`is_ood`. ``rate`` is 0.0 when there are no pairs.

    Raises:
        ConfigError: on a non-finite score or a bad threshold.
    """
    e = np.asarray(e_values, dtype=np.float64).ravel()
    if not np.isfinite(e).all():
        bad = int(np.flatnonzero(~np.isfinite(e))[0])
        raise ConfigError(f"e_values: non-finite score {e[bad]} at flat index {bad}")
    levels = sorted({_check_threshold(t) for t in thresholds})
    if not levels:
        raise ConfigError("thresholds: expected at least one threshold, got none")
    ordered = np.sort(e)
    table = []
    for t in levels:
        flagged = int(np.searchsorted(ordered, t, side="left"))
        table.append({"e_o": t, "n_flagged": flagged, "rate": flagged / e.size if e.size else 0.0})
    return {"n_pairs": int(e.size), "table": table}
