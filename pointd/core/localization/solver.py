"""Relative localization from motion and robot identification (thesis 4.4, 5.2).

The user follows a moving robot with their arm; every pointing ray (origin, direction) in the
user frame {H} is paired with the robot's position in its odometry frame {R}. We estimate the
4-DoF transform T_hr (p_H = Rz(yaw) p_R + t) that minimises the thesis objective (eq. 4.6):
the mean unsigned angle between each ray and the line from its origin to the transformed point.

Why not the thesis's BFGS from a zero guess: that objective has wrong local minima as soon as the
robot's yaw or origin is far from the user's, so the solve here is global, then exact:

1. Global start in closed form. The squared point-to-line distance is quadratic in
   (t, cos yaw, sin yaw); t is eliminated exactly, leaving a degree-2 trigonometric polynomial in
   yaw whose minima (at most two: a planar path always has a mirror, points behind the eyes) are
   found by a scan plus Newton steps, then scored on the angle objective.
2. Exact polish: Newton's method on sum(angle_i) itself, with its analytic gradient and Hessian
   (the gnomonic residual e_i, |e_i| = tan(angle_i), is rational in (t, cos, sin)), made positive
   definite where needed, with Levenberg-Marquardt fallbacks (a majorising curvature for pairs at
   the kink |e_i| = 0, a chordal metric while points are behind the eyes).
3. Ambiguous windows (short, nearly straight paths, large uncertainty) have several basins of
   similar residual: starts with the mean depth pinned at 0.5-16 m find them, and competitive
   ones from other basins are polished too.

The Newton iterations run in a small numba kernel (compiled once, cached on disk): with a few
hundred pairs, numpy's per-call overhead would otherwise dominate. Everything is pure and
deterministic; the online classes take timestamps as arguments.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dposv as _dposv

from pointd.core.localization.kernels import _k_polish

log = logging.getLogger(__name__)

_KINK = 0.05  # pairs with |e| below this x the mean use the majorising curvature
_SCAN = np.linspace(-math.pi, math.pi, 180, endpoint=False)
_SCAN_CS = np.stack([np.cos(_SCAN), np.sin(_SCAN)])
_PREV = np.roll(np.arange(len(_SCAN)), 1)
_NEXT = np.roll(np.arange(len(_SCAN)), -1)
_DEFAULT_THRESHOLD = math.radians(10.0)
_DEPTHS = 0.5 * 2.0 ** np.arange(0.0, 5.5, 0.5)  # m, 0.5-16: pinned mean depths of starts
_WIDE_SEARCH_UNCERTAINTY = 0.5  # m: above this the window is ambiguous, search wider
_WIDE_SEARCH_RESIDUAL = math.radians(20.0)  # a fit this bad is probably the wrong basin
_MAX_POLISH = 4  # starts polished per solve, at most
_COMPETITIVE = 6.0  # a start is worth polishing if its mean angle < this x the best so far
_SAME_BASIN_YAW = 0.3  # rad: starts this close in yaw to a polished one are skipped

def _rz(yaw: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

def _wrap(angle: float) -> float:
    """Wrap an angle into (-pi, pi]."""
    a = math.remainder(angle, 2.0 * math.pi)
    return math.pi if a == -math.pi else a

@dataclass(frozen=True)
class Estimate:
    """An estimate of T_hr: p_H = Rz(yaw) p_R + translation.

    `residual` is the mean unsigned ray-point angle (eq. 4.6, radians). `uncertainty` is the
    1-sigma horizontal uncertainty, in metres, of the user's position as the robot would compute
    it (T_hr^-1 of the user's origin), i.e. of the thesis's head-position error metric. It comes
    from the Gauss-Newton covariance of the angular residuals, inflated for their autocorrelation
    (arm lag and tremor make neighbouring samples far from independent), so it covers the random
    part only: a systematic bias (pointing-model error, uncompensated lag) adds to it (in the
    benchmark the error is within 2 sigma in about 30-70% of windows). It is `inf` when the
    geometry does not constrain the transform (`degenerate`). `score` is the negative
    log-likelihood per sample under a PointingNoise model (refine_correlated), NaN when not
    computed.
    """

    yaw: float
    translation: NDArray[np.float64]
    residual: float
    uncertainty: float = math.inf
    n: int = 0
    degenerate: bool = False
    iterations: int = 0
    score: float = math.nan

    @property
    def rotation(self) -> NDArray[np.float64]:
        """Rotation matrix about z by `yaw`."""
        return _rz(self.yaw)

    @property
    def params(self) -> NDArray[np.float64]:
        """[tx, ty, tz, yaw], the thesis's rho (eq. 4.8)."""
        return np.array([*self.translation, self.yaw])

    def transform(self, points: ArrayLike) -> NDArray[np.float64]:
        """Map robot-frame points (M,3) or (3,) into the user frame {H}."""
        p = np.asarray(points, dtype=float)
        return p @ self.rotation.T + self.translation

    def inverse_transform(self, points: ArrayLike) -> NDArray[np.float64]:
        """Map user-frame points (M,3) or (3,) into the robot frame {R} (e.g. a pointed target)."""
        p = np.asarray(points, dtype=float)
        return (p - self.translation) @ self.rotation

def mean_angle(
    origins: NDArray[np.float64],
    directions: NDArray[np.float64],
    points_h: NDArray[np.float64],
) -> float:
    """Mean unsigned angle (radians) between rays and the lines from their origins to points."""
    v = points_h - origins
    dots = np.einsum("ij,ij->i", directions, v)
    crosses = np.linalg.norm(np.cross(directions, v), axis=1)
    return float(np.mean(np.arctan2(crosses, dots)))

def _validate(
    origins: ArrayLike, directions: ArrayLike, points: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    arrays = []
    for name, a in (("origins", origins), ("directions", directions), ("points", points)):
        try:
            arr = np.asarray(a, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} is not a numeric array: {exc}") from exc
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains non-finite values")
        arrays.append(arr)
    o, d, p = arrays
    if not (len(o) == len(d) == len(p)):
        raise ValueError(
            f"mismatched lengths: {len(o)} origins, {len(d)} directions, {len(p)} points"
        )
    if len(o) < 3:
        raise ValueError(f"need at least 3 ray-point pairs, got {len(o)}")
    norms = np.linalg.norm(d, axis=1)
    if np.any(norms < 1e-12):
        raise ValueError("directions contains zero-length vectors")
    return o, d / norms[:, None], p

def _perpendicular_basis(
    d: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit vectors u1, u2 (N,3) with (u1, u2, d) orthonormal (Duff et al. 2017, branch-free)."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    sign = np.where(dz >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + dz)
    b = dx * dy * a
    u1 = np.column_stack([1.0 + sign * dx * dx * a, sign * b, -sign * dx])
    u2 = np.column_stack([b, sign + dy * dy * a, -dy])
    return u1, u2

def _trig_minima(sq: NDArray[np.float64]) -> list[float]:
    """Local minima over yaw of u^T sq u, u = (cos yaw, sin yaw, 1): a scan, then Newton."""
    cs = _SCAN_CS
    f = (
        sq[0, 0] * cs[0] ** 2
        + sq[1, 1] * cs[1] ** 2
        + 2 * sq[0, 1] * cs[0] * cs[1]
        + 2 * sq[0, 2] * cs[0]
        + 2 * sq[1, 2] * cs[1]
    )
    minima = []
    for yaw in _SCAN[(f <= f[_PREV]) & (f < f[_NEXT])]:
        for _ in range(4):
            cy, sy = math.cos(yaw), math.sin(yaw)
            d1 = (
                2 * (sq[1, 1] - sq[0, 0]) * cy * sy
                + 2 * sq[0, 1] * (cy * cy - sy * sy)
                - 2 * sq[0, 2] * sy
                + 2 * sq[1, 2] * cy
            )
            d2 = (
                2 * (sq[1, 1] - sq[0, 0]) * (cy * cy - sy * sy)
                - 8 * sq[0, 1] * cy * sy
                - 2 * sq[0, 2] * cy
                - 2 * sq[1, 2] * sy
            )
            if d2 <= 0:
                break
            yaw -= d1 / d2
            if abs(d1) <= 1e-12 * d2:
                break
        minima.append(float(yaw))
    return minima

def _design(
    u: NDArray[np.float64], o: NDArray[np.float64], p: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rows r with r @ y = u . (Rz(yaw) p + t - o) for y = [t, cos yaw, sin yaw, 1]."""
    out = np.empty((len(u), 6))
    out[:, :3] = u
    out[:, 3] = u[:, 0] * p[:, 0] + u[:, 1] * p[:, 1]
    out[:, 4] = u[:, 1] * p[:, 0] - u[:, 0] * p[:, 1]
    out[:, 5] = u[:, 2] * p[:, 2] - np.einsum("ij,ij->i", u, o)
    return out

def _lift(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """[tx, ty, tz, yaw] -> y = [tx, ty, tz, cos yaw, sin yaw, 1], in which v_i is linear."""
    return np.array([x[0], x[1], x[2], math.cos(x[3]), math.sin(x[3]), 1.0])

# ------------------------------------------------------------------------------------------------
# The polish kernel, compiled with numba: Python-level numpy overhead per Newton iteration (tens
# of small array operations) would otherwise dominate a window of a few hundred pairs.
# ------------------------------------------------------------------------------------------------

class _Problem:
    """Per-window precomputation shared by the closed-form rounds and the polish.

    With y = _lift(x), v_i = Rz(yaw) p_i + t - o_i = G_i y, so the components of v_i across the
    ray (in an orthonormal basis of the plane perpendicular to d_i) are `m2 @ y` and along the ray
    `md @ y`: each objective evaluation is two small mat-vec products.
    """

    def __init__(
        self, o: NDArray[np.float64], d: NDArray[np.float64], p: NDArray[np.float64]
    ) -> None:
        self.o, self.d, self.p = o, d, p
        n = len(o)
        u1, u2 = _perpendicular_basis(d)
        basis = np.empty((2 * n, 3))  # rows u1_0, u2_0, u1_1, ...
        basis[0::2], basis[1::2] = u1, u2
        self.m2 = _design(basis, np.repeat(o, 2, axis=0), np.repeat(p, 2, axis=0))
        self.m2 = np.ascontiguousarray(self.m2)
        self.md = np.ascontiguousarray(_design(d, o, p))
        self.kk = self.m2.T @ self.m2  # sum |perp_i|^2 = y^T kk y
        spread = p - p.mean(axis=0)
        self.extent = float(np.sqrt(np.max(np.einsum("ij,ij->i", spread, spread))))

    # -- step 1: closed form -----------------------------------------------------------------
    def closed_form(self) -> list[NDArray[np.float64]]:
        """Global minima over yaw of the point-to-line cost sum |perp_i|^2, t eliminated exactly
        (t = tmat @ u for u = (cos yaw, sin yaw, 1); the cost is then u^T sq u)."""
        kk = self.kk
        a, b = kk[:3, :3], kk[:3, 3:]
        try:
            tmat = -np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            tmat = -np.linalg.lstsq(a, b, rcond=None)[0]
        lift = np.vstack([tmat, np.eye(3)])  # y = lift @ u
        sq = lift.T @ kk @ lift
        return [
            np.array([*(tmat @ [math.cos(yaw), math.sin(yaw), 1.0]), _wrap(yaw)])
            for yaw in _trig_minima(sq)
        ]

    def pinned_starts(self, depths: NDArray[np.float64]) -> NDArray[np.float64]:
        """Starts (K,4) from the point-to-line cost with the mean along-ray distance pinned to
        each depth: a linear constraint that stops the cost from collapsing the trajectory onto
        the eyes, where every line passes (the trap of short, nearly straight windows)."""
        kk = self.kk
        mean_md = self.md.mean(axis=0)
        kkt = np.zeros((4, 4))
        kkt[:3, :3], kkt[:3, 3], kkt[3, :3] = kk[:3, :3], mean_md[:3], mean_md[:3]
        rhs = np.zeros((4, 4))
        rhs[:3, :3] = -kk[:3, 3:]
        rhs[3, :3] = -mean_md[3:]
        rhs[3, 3] = 1.0  # the depth column
        try:
            sol = np.linalg.solve(kkt, rhs)[:3]
        except np.linalg.LinAlgError:
            return np.zeros((0, 4))
        tmats = sol[None, :, :3].repeat(len(depths), axis=0)
        tmats[:, :, 2] += depths[:, None] * sol[None, :, 3]  # t = tmat(D) @ u
        lifts = np.concatenate([tmats, np.broadcast_to(np.eye(3), (len(depths), 3, 3))], axis=1)
        sqs = np.einsum("kia,ij,kjb->kab", lifts, kk, lifts)
        cs = _SCAN_CS
        f = (
            sqs[:, 0, 0, None] * cs[0] ** 2
            + sqs[:, 1, 1, None] * cs[1] ** 2
            + 2 * sqs[:, 0, 1, None] * cs[0] * cs[1]
            + 2 * sqs[:, 0, 2, None] * cs[0]
            + 2 * sqs[:, 1, 2, None] * cs[1]
        )
        k_idx, j_idx = np.nonzero((f <= f[:, _PREV]) & (f < f[:, _NEXT]))
        u = np.stack([cs[0, j_idx], cs[1, j_idx], np.ones(len(j_idx))], axis=1)
        t = np.einsum("kij,kj->ki", tmats[k_idx], u)
        return np.column_stack([t, _SCAN[j_idx]])

    def scores(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Mean angle at each of K parameter vectors (K,4), vectorised."""
        ys = np.column_stack([xs[:, :3], np.cos(xs[:, 3]), np.sin(xs[:, 3]), np.ones(len(xs))])
        perp = (self.m2 @ ys.T).reshape(-1, 2, len(xs))
        along = self.md @ ys.T
        return np.arctan2(np.hypot(perp[:, 0], perp[:, 1]), along).mean(axis=0)

    # -- step 2: exact polish ----------------------------------------------------------------
    def _state(self, x: NDArray[np.float64]) -> tuple[float, NDArray | None, NDArray, NDArray]:
        """Mean angle at x and, when every point is in front of its ray's origin, the gnomonic
        residuals e (N,2) (|e_i| = tan angle_i), the along-ray components (N,) and y."""
        y = _lift(x)
        along = self.md @ y
        perp = (self.m2 @ y).reshape(-1, 2)
        s = np.hypot(perp[:, 0], perp[:, 1])
        if float(along.min()) <= 1e-9:
            return float(np.arctan2(s, along).sum()) / len(s), None, along, y
        return float(np.arctan(s / along).sum()) / len(s), perp / along[:, None], along, y

    def polish(
        self, x: NDArray[np.float64], max_iter: int = 50, tol: float = 1e-8
    ) -> tuple[NDArray[np.float64], float, int]:
        """Minimise the mean angle from x (see _k_polish); returns (x, mean angle, iterations)."""
        x, f, it = _k_polish(self.m2, self.md, np.asarray(x, dtype=float), max_iter, tol, _KINK)
        x[3] = _wrap(x[3])
        return x, float(f), int(it)

    # -- uncertainty -------------------------------------------------------------------------
    def uncertainty(self, x: NDArray[np.float64]) -> float:
        """1-sigma horizontal error (m) of the user's origin mapped into {R}; see Estimate."""
        n = len(self.o)
        _, e, along, y = self._state(x)
        if n <= 4 or self.extent < 1e-6 or e is None:
            return math.inf
        de_dy = (self.m2.reshape(-1, 2, 6) - e[:, :, None] * self.md[:, None, :]) / along[
            :, None, None
        ]
        cy, sy = y[3], y[4]
        d2 = de_dy.reshape(-1, 6)
        jac = np.column_stack([d2[:, :3], d2[:, 4] * cy - d2[:, 3] * sy])
        jtj = jac.T @ jac
        ef = e.reshape(-1)
        ee = float(ef @ ef)
        sigma2 = ee / (2 * n - 4)
        # Effective sample size from the lag-1 autocorrelation of the residuals.
        rho = float(ef[2:] @ ef[:-2]) / ee if ee > 0 else 0.0
        rho = min(max(rho, 0.0), 0.98)
        _, inv, info = _dposv(jtj, np.eye(4))
        # diag(inv) * diag(jtj) >= 1, and huge when jtj is nearly singular.
        if info != 0 or not np.all(np.isfinite(inv)) or np.max(np.diag(inv) * np.diag(jtj)) > 1e10:
            return math.inf
        cov = inv * (sigma2 * (1.0 + rho) / (1.0 - rho))
        # User origin in {R}: u = Rz(-yaw)(-t); Jacobian of its horizontal part in [t, yaw].
        tx, ty = x[0], x[1]
        jac_u = np.array(
            [
                [-cy, -sy, 0.0, sy * tx - cy * ty],
                [sy, -cy, 0.0, cy * tx + sy * ty],
            ]
        )
        var = float(np.trace(jac_u @ cov @ jac_u.T))
        return math.sqrt(max(var, 0.0))

def _solve(prob: _Problem, initial: NDArray[np.float64] | None) -> Estimate:
    n = len(prob.o)
    if prob.extent < 1e-6:
        # All robot positions identical: yaw is unobservable. Put the point on the mean ray at
        # the distance the rays suggest (none: unit distance) and flag it.
        log.debug("degenerate localization window: robot did not move (%d pairs)", n)
        mean_dir = prob.d.mean(axis=0)
        norm = float(np.linalg.norm(mean_dir))
        mean_dir = mean_dir / norm if norm > 1e-12 else np.array([1.0, 0.0, 0.0])
        target = prob.o.mean(axis=0) + mean_dir
        t = target - prob.p[0]
        x = np.array([*t, 0.0])
        return Estimate(0.0, t, prob._state(x)[0], math.inf, n, True, 0)

    # Start from the free closed form (or the caller's guess, if it fits better).
    starts = prob.closed_form()
    if initial is not None:
        starts.insert(0, np.array(initial, dtype=float))
    pre = prob.scores(np.array(starts))
    first = starts[int(np.argmin(pre))]
    x, f, it = prob.polish(first.copy())
    best = (f, x, it)
    unc = prob.uncertainty(x)
    if unc > _WIDE_SEARCH_UNCERTAINTY or f > _WIDE_SEARCH_RESIDUAL:
        # Ambiguous window (short, nearly straight) or a poor fit: several basins of similar
        # residual. Starts pinned at several depths find them; polish those from other basins
        # (other yaw) that look competitive, briefly first, to convergence if they catch up.
        extra = prob.pinned_starts(_DEPTHS)
        pre = prob.scores(extra) if len(extra) else np.zeros(0)
        tried = [first[3], x[3]]
        n_polished = 1
        for i in np.argsort(pre):
            if n_polished >= _MAX_POLISH or pre[i] > _COMPETITIVE * best[0]:
                break
            start = extra[i]
            if any(abs(_wrap(start[3] - yaw)) < _SAME_BASIN_YAW for yaw in tried):
                continue
            tried.append(start[3])
            n_polished += 1
            x, f, it = prob.polish(start.copy(), max_iter=2)
            if f < 1.02 * best[0]:
                x, f, it2 = prob.polish(x)
                it += it2
            tried.append(x[3])
            if f < best[0]:
                best = (f, x, it)
        if best[1] is not x or n_polished > 1:
            unc = prob.uncertainty(best[1])
    f, x, it = best
    return Estimate(float(x[3]), x[:3].copy(), f, unc, n, not math.isfinite(unc), it)

def localize(
    origins: ArrayLike,
    directions: ArrayLike,
    points: ArrayLike,
    initial: Estimate | None = None,
) -> Estimate:
    """Estimate T_hr from rays in {H} and robot positions in {R} (N,3 each, N >= 3).

    Global (no initial guess needed); `initial` (e.g. the previous online estimate) is added as
    one more candidate. Raises ValueError on malformed input; a window where the robot did not move
    returns an estimate flagged `degenerate` with infinite uncertainty.
    """
    o, d, p = _validate(origins, directions, points)
    x0 = None if initial is None else initial.params
    return _solve(_Problem(o, d, p), x0)

def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the solver kernels now, e.g. at daemon start,
    so the first real solve does not pay for it (seconds without a cache)."""
    t = np.linspace(0.0, 2.0, 20)
    points = np.column_stack([np.cos(t), np.sin(t), 0.1 * t])
    origins = np.zeros((20, 3))
    localize(origins, points + [2.0, 0.0, 0.0], points)
