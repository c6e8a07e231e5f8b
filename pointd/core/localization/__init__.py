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
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular as _solve_triangular
from scipy.linalg.lapack import dposv as _dposv

log = logging.getLogger(__name__)
_njit = njit(cache=True)

__all__ = [
    "Estimate",
    "Identification",
    "MultiLocalizer",
    "OnlineLocalizer",
    "PointingNoise",
    "identify",
    "identify_lagged",
    "localize",
    "localize_lagged",
    "mean_angle",
    "pair_by_time",
    "refine_correlated",
    "warm_up",
]

_EPS_E = 1e-12  # floor on the tangent residual |e| (radians)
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
DEFAULT_LAGS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)  # s, the arm trailing the robot
MIN_LAG_WINDOW = 2.5  # s: shorter windows do not constrain the lag (benchmark: it overfits)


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


@_njit
def _k_state(m2, md, x, e, along):  # noqa: ANN001, ANN202
    """Mean angle at x = [t, yaw]; fills e (N,2) (gnomonic residuals) and along (N,).
    Returns (mean angle, whether some point is behind its ray's origin)."""
    n = md.shape[0]
    c, s = math.cos(x[3]), math.sin(x[3])
    y = (x[0], x[1], x[2], c, s, 1.0)
    total = 0.0
    behind = False
    for i in range(n):
        al = 0.0
        p0 = 0.0
        p1 = 0.0
        for j in range(6):
            al += md[i, j] * y[j]
            p0 += m2[2 * i, j] * y[j]
            p1 += m2[2 * i + 1, j] * y[j]
        along[i] = al
        total += math.atan2(math.hypot(p0, p1), al)
        if al <= 1e-9:
            behind = True
            e[i, 0] = p0
            e[i, 1] = p1
        else:
            e[i, 0] = p0 / al
            e[i, 1] = p1 / al
    return total / n, behind


@_njit
def _k_to_x(gy, hy, c, s, g, h):  # noqa: ANN001, ANN202
    """Chain y-space gradient (6) and Hessian (6x6) to x = [t, yaw] (no d2y/dyaw2 term)."""
    for a in range(3):
        g[a] = gy[a]
        for b in range(3):
            h[a, b] = hy[a, b]
        h[a, 3] = -s * hy[a, 3] + c * hy[a, 4]
        h[3, a] = h[a, 3]
    g[3] = -s * gy[3] + c * gy[4]
    h[3, 3] = s * s * hy[3, 3] - 2.0 * s * c * hy[3, 4] + c * c * hy[4, 4]


@_njit
def _k_newton(m2, md, x, e, along, kink_frac, g, h_full, h_psd):  # noqa: ANN001, ANN202
    """Gradient and Hessians of sum(atan|e_i|) in x (all points in front): the exact Hessian
    and its PSD Gauss-Newton part, where pairs near the kink |e| = 0 get the majorising IRLS
    curvature (the exact model, linear along e/|e| there, overshoots through the kink)."""
    n = md.shape[0]
    rsum = 0.0
    for i in range(n):
        rsum += math.sqrt(max(e[i, 0] ** 2 + e[i, 1] ** 2, _EPS_E * _EPS_E))
    kink_r = kink_frac * rsum / n
    gy = np.zeros(6)
    h_gn = np.zeros((6, 6))
    h_ex = np.zeros((6, 6))
    h_kk = np.zeros((6, 6))
    d0 = np.empty(6)
    d1 = np.empty(6)
    je = np.empty(6)
    q = np.empty(6)
    for i in range(n):
        inv = 1.0 / along[i]
        e0, e1 = e[i, 0], e[i, 1]
        r2 = e0 * e0 + e1 * e1
        r = math.sqrt(max(r2, _EPS_E * _EPS_E))
        r2p = 1.0 + r2
        a = 1.0 / (r * r2p)  # phi'(r) / r for phi = atan
        b = -2.0 * r / (r2p * r2p)  # phi''(r)
        for j in range(6):
            d0[j] = (m2[2 * i, j] - e0 * md[i, j]) * inv  # de/dy = (M - e m^T) / den
            d1[j] = (m2[2 * i + 1, j] - e1 * md[i, j]) * inv
            je[j] = (e0 * d0[j] + e1 * d1[j]) / r  # d|e|/dy
            q[j] = je[j] / r2p  # d phi / dy
            gy[j] += q[j]
        kink = r < kink_r
        for j in range(6):
            for k in range(6):
                jj = je[j] * je[k]
                h_gn[j, k] += a * (d0[j] * d0[k] + d1[j] * d1[k] - jj)
                # Second derivatives of the rational e: -(q m^T + m q^T) / den.
                h_ex[j, k] += b * jj - (q[j] * md[i, k] + md[i, j] * q[k]) * inv
                if kink:
                    h_kk[j, k] += a * jj
    c, s = math.cos(x[3]), math.sin(x[3])
    _k_to_x(gy, h_gn + h_ex, c, s, g, h_full)
    h_full[3, 3] -= c * gy[3] + s * gy[4]  # d2y/dyaw2 = -(cos, sin)
    g_unused = np.empty(4)
    _k_to_x(gy, h_gn + h_kk, c, s, g_unused, h_psd)


@_njit
def _k_far(m2, md, x, g, h_psd):  # noqa: ANN001, ANN202
    """Gradient of sum(angle) and a PSD metric (Gauss-Newton of the chordal residual v/|v| - d),
    valid when points lie behind the eyes."""
    n = md.shape[0]
    c, s = math.cos(x[3]), math.sin(x[3])
    y = (x[0], x[1], x[2], c, s, 1.0)
    gy = np.zeros(6)
    hy = np.zeros((6, 6))
    v = np.empty((3, 6))
    proj = np.empty((3, 6))
    for i in range(n):
        for j in range(6):
            v[0, j] = m2[2 * i, j]
            v[1, j] = m2[2 * i + 1, j]
            v[2, j] = md[i, j]
        loc = np.zeros(3)
        for k in range(3):
            for j in range(6):
                loc[k] += v[k, j] * y[j]
        sn = max(math.hypot(loc[0], loc[1]), _EPS_E)
        rho2 = sn * sn + loc[2] * loc[2]
        rho = math.sqrt(rho2)
        dp0 = loc[0] * loc[2] / (sn * rho2)  # d angle / d perp
        dp1 = loc[1] * loc[2] / (sn * rho2)
        dal = -sn / rho2  # d angle / d along
        for j in range(6):
            gy[j] += dp0 * v[0, j] + dp1 * v[1, j] + dal * v[2, j]
            vhv = (loc[0] * v[0, j] + loc[1] * v[1, j] + loc[2] * v[2, j]) / rho
            for k in range(3):
                proj[k, j] = (v[k, j] - loc[k] / rho * vhv) / rho
        for j in range(6):
            for k in range(6):
                hy[j, k] += (
                    proj[0, j] * proj[0, k] + proj[1, j] * proj[1, k] + proj[2, j] * proj[2, k]
                )
    _k_to_x(gy, hy, c, s, g, h_psd)


@_njit
def _k_cholesky_step(h, g, step):  # noqa: ANN001, ANN202
    """step = -h^-1 g by Cholesky; False if h is not (numerically) positive definite."""
    lo = np.zeros((4, 4))
    for i in range(4):
        for j in range(i + 1):
            acc = h[i, j]
            for k in range(j):
                acc -= lo[i, k] * lo[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                lo[i, i] = math.sqrt(acc)
            else:
                lo[i, j] = acc / lo[j, j]
    z = np.empty(4)
    for i in range(4):
        acc = -g[i]
        for k in range(i):
            acc -= lo[i, k] * z[k]
        z[i] = acc / lo[i, i]
    for i in range(3, -1, -1):
        acc = z[i]
        for k in range(i + 1, 4):
            acc -= lo[k, i] * step[k]
        step[i] = acc / lo[i, i]
    return np.all(np.isfinite(step))


@_njit
def _k_polish(m2, md, x0, max_iter, tol, kink_frac):  # noqa: ANN001, ANN202
    """Minimise the mean angle from x0: Newton's method on the exact Hessian (made positive
    definite where it is not) with backtracking; Levenberg-Marquardt on its Gauss-Newton part
    when that fails, and on the chordal metric while points are behind the eyes."""
    n = md.shape[0]
    x = x0.copy()
    e, along = np.empty((n, 2)), np.empty(n)
    e_new, along_new = np.empty((n, 2)), np.empty(n)
    f, behind = _k_state(m2, md, x, e, along)
    g, step = np.empty(4), np.empty(4)
    h_full, h_psd = np.empty((4, 4)), np.empty((4, 4))
    mu = 0.0
    it = 0
    while it < max_iter:
        it += 1
        if behind:
            _k_far(m2, md, x, g, h_psd)
        else:
            _k_newton(m2, md, x, e, along, kink_frac, g, h_full, h_psd)
        newton = use_newton = not behind and mu == 0.0
        if use_newton:
            newton = _k_cholesky_step(h_full, g, step)
            if not newton:
                lam, vec = np.linalg.eigh(h_full)
                big = np.max(np.abs(lam))
                lam = np.maximum(np.abs(lam), 1e-8 * big + 1e-300)
                step[:] = -(vec @ ((vec.T @ g) / lam))
        base = step.copy()
        scale = np.max(np.abs(h_psd))
        accepted = False
        f_new, behind_new = f, behind
        x_new = x.copy()
        for attempt in range(16):
            if use_newton and attempt < 4:  # the Newton step, backtracking
                if attempt:
                    step[:] = base * 0.5**attempt
                    newton = False
                ok = np.all(np.isfinite(step))
            else:  # Levenberg-Marquardt on the PSD part
                newton = False
                mu = max(mu, 1e-6)
                damped = h_psd.copy()
                for k in range(4):
                    damped[k, k] += mu * (h_psd[k, k] + 1e-12 * scale + 1e-300)
                ok = _k_cholesky_step(damped, g, step)
                mu *= 10.0
            if ok:
                x_new = x + step
                f_new, behind_new = _k_state(m2, md, x_new, e_new, along_new)
                if f_new <= f:
                    accepted = True
                    break
        if not accepted:
            break
        decrement = -0.5 * (g[0] * step[0] + g[1] * step[1] + g[2] * step[2] + g[3] * step[3])
        done = (
            newton
            and (decrement <= tol * f * n or f - f_new <= tol * f or np.max(np.abs(step)) < 1e-9)
        ) or f - f_new <= 1e-3 * tol * f  # stalled (e.g. pinned at a kink)
        x = x_new
        f, behind = f_new, behind_new
        e, e_new = e_new, e
        along, along_new = along_new, along
        mu = 0.0 if mu <= 1e-4 else mu * 0.01  # undo the last x10 and relax
        if done and not behind:
            break
    return x, f, it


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


def identify(
    origins: ArrayLike,
    directions: ArrayLike,
    candidates: Mapping[str, ArrayLike],
) -> list[tuple[str, Estimate]]:
    """Localize one set of rays against each candidate robot's positions (thesis 5.2).

    Returns (name, estimate) pairs sorted by residual, smallest first: the first is the robot the
    user most likely followed. The raw mean angle was kept as the score after measuring
    alternatives on the benchmark (2 and 5 s windows, 150-300 replicas per sigma): RMS, median,
    range-weighted angles, a whitened (GLS) residual with the simulator's own noise covariance,
    an uncertainty (evidence) term, an acceleration-profile correlation and plausibility gates
    (fitted path under the ground, nearer than 0.5 m or farther than 15 m) each moved the rate by
    at most 1-2 points or lowered it. Short-window misses come from the slow pointing wobble
    (without it, 2 s identification is 93% instead of 81-84%). With timestamps,
    identify_lagged(..., noise=PointingNoise()) models that wobble and does better (see there).
    Where pointd chooses the paths it does not need to: the daemon's session patterns
    (pointd.core.interaction.session_patterns) carry opposite vertical waves, and on them this ranking
    picks the followed robot from 2 s windows in every benchmark replica (see
    benchmarks/localization.py).
    """
    if not candidates:
        raise ValueError("no candidate robots")
    ranked = [(name, localize(origins, directions, pts)) for name, pts in candidates.items()]
    ranked.sort(key=lambda item: item[1].residual)
    return ranked


def identify_lagged(
    ray_times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    candidates: Mapping[str, tuple[ArrayLike, ArrayLike]],
    lags: Iterable[float] = DEFAULT_LAGS,
    max_gap: float = 0.5,
    min_duration: float | None = None,
    noise: PointingNoise | None = None,
) -> list[tuple[str, Estimate, float]]:
    """identify() from timestamped rays and raw odometry, estimating each candidate's arm lag.

    `candidates` maps a name to (pose_times, positions) in that robot's frame. Returns
    (name, estimate, lag) sorted best first. Why lags: the arm trails the followed robot, and at
    triangle corners that lag costs the right candidate more residual than shape mismatch costs
    the wrong one.

    With `noise` (a PointingNoise), every (candidate, lag) fit is refined by refine_correlated and
    candidates are ranked by its `score`, the whitened residual; the lag is searched at any window
    length unless `min_duration` says otherwise. On the benchmark (sigma 0.005, 400 replicas)
    this raises identification at 2 s from 77% (mean angle) to 85%, at 5 s from 98% to 99%.
    Without `noise`, candidates are ranked by mean angle (localize_lagged) and windows shorter
    than `min_duration` (default MIN_LAG_WINDOW: the mean angle overfits the lag there) use the
    smallest lag only, so this then equals identify.
    """
    if not candidates:
        raise ValueError("no candidate robots")
    lags = tuple(lags)
    if min_duration is None:
        min_duration = MIN_LAG_WINDOW if noise is None else 0.0
    ranked = [
        (
            name,
            *localize_lagged(
                ray_times, origins, directions, *poses, lags, max_gap, None, min_duration, noise
            ),
        )
        for name, poses in candidates.items()
    ]
    ranked.sort(key=lambda item: _rank_key(item[1], noise))
    return ranked


def pair_by_time(
    ray_times: ArrayLike,
    pose_times: ArrayLike,
    positions: ArrayLike,
    lag: float = 0.0,
    max_gap: float = 0.5,
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Robot positions at each ray's time minus `lag`, linearly interpolated between poses.

    Returns (valid mask over rays, positions (M,3) of the valid rays). A ray is valid when poses
    bracket its (lagged) time at most `max_gap` seconds apart, or a pose has exactly its time.
    `pose_times` must be increasing."""
    tr = np.asarray(ray_times, dtype=float) - lag
    tp = np.asarray(pose_times, dtype=float)
    pp = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(tp) == 0:
        return np.zeros(len(tr), dtype=bool), np.zeros((0, 3))
    hi = np.searchsorted(tp, tr, side="left")  # first pose at or after the ray
    exact = (hi < len(tp)) & (tp[np.minimum(hi, len(tp) - 1)] == tr)
    inside = (hi > 0) & (hi < len(tp))
    hi_c = np.clip(hi, 1, len(tp) - 1)
    gap_ok = (tp[hi_c] - tp[hi_c - 1]) <= max_gap
    valid = exact | (inside & gap_ok)
    if len(tp) == 1:
        return valid, np.repeat(pp, int(valid.sum()), axis=0)
    h = hi_c[valid]
    a = ((tr[valid] - tp[h - 1]) / (tp[h] - tp[h - 1]))[:, None]
    out = pp[h - 1] + a * (pp[h] - pp[h - 1])
    ex = exact[valid]
    out[ex] = pp[np.minimum(hi[valid][ex], len(tp) - 1)]
    return valid, out


def _lagged_pairs(
    ray_times: NDArray[np.float64],
    pose_times: ArrayLike,
    positions: ArrayLike,
    lags: tuple[float, ...] | list[float],
    max_gap: float,
) -> tuple[NDArray[np.bool_], list[NDArray[np.float64]]]:
    """The rays pairable at every lag (mask) and, per lag, the robot positions for those rays:
    residuals at different lags then compare like with like."""
    masks, points = [], []
    for lag in lags:
        valid, pts = pair_by_time(ray_times, pose_times, positions, lag, max_gap)
        masks.append(valid)
        points.append(pts)
    common = np.logical_and.reduce(masks)
    return common, [pts[common[valid]] for valid, pts in zip(masks, points, strict=True)]


def localize_lagged(
    ray_times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    pose_times: ArrayLike,
    positions: ArrayLike,
    lags: Iterable[float] = DEFAULT_LAGS,
    max_gap: float = 0.5,
    initial: Estimate | None = None,
    min_duration: float = MIN_LAG_WINDOW,
    noise: PointingNoise | None = None,
) -> tuple[Estimate, float]:
    """Localize while also estimating how far (s) the arm lags the robot.

    People follow a moving robot a little late; pairing each ray with the robot position `lag`
    seconds earlier removes that systematic error. Every lag in `lags` is tried on the rays that
    are pairable at all of them (so residuals compare like with like), warm-starting each solve
    from the previous one; returns the estimate with the smallest residual and its lag. Windows
    shorter than `min_duration` seconds cannot tell a lag from a shift of the path, so only the
    smallest lag is used there. With `noise`, each lag's solve is refined by refine_correlated
    and the smallest `score` wins instead."""
    lags = sorted(float(x) for x in lags)
    if not lags:
        raise ValueError("no lags to try")
    tr = np.asarray(ray_times, dtype=float)
    if len(tr) and tr.max() - tr.min() < min_duration:
        lags = lags[:1]
    o, d = np.asarray(origins, dtype=float), np.asarray(directions, dtype=float)
    common, points = _lagged_pairs(tr, pose_times, positions, lags, max_gap)
    chol = None if noise is None else noise.cholesky(tr[common])
    best: tuple[Estimate, float] | None = None
    guess = initial
    for lag, pts in zip(lags, points, strict=True):
        est = guess = localize(o[common], d[common], pts, initial=guess)
        if noise is not None:
            est = refine_correlated(tr[common], o[common], d[common], pts, guess, noise, chol=chol)
        if best is None or _rank_key(est, noise) < _rank_key(best[0], noise):
            best = (est, lag)
    assert best is not None
    return best


def _rank_key(est: Estimate, noise: PointingNoise | None) -> float:
    """What lags and candidates are compared by: the mean angle, or the score under `noise`."""
    return est.residual if noise is None else est.score


# ------------------------------------------------------------------------------------------------
# Correlated pointing noise
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointingNoise:
    """How a person's pointing direction wanders about the true one: a sum of AR(1) processes.

    Each is a small rotation about the eyes with a standard deviation (radians) and a correlation
    time (s): a slow wobble (the arm drifting off and being corrected) and a fast tremor, plus a
    white floor for the sensor. Why it matters: the slow wobble is correlated over ~a second, so
    over a 2 s window it looks like a shape; a decoy robot's path can bend to fit it as well as
    the followed robot's path fits it. Weighting residuals by this covariance (generalised least
    squares) discounts what the wobble explains and keeps what only a shape mismatch explains.
    The defaults are the benchmark simulator's person (benchmarks/lfm_cases.py), whose thesis-
    method results match the thesis's (4.4.4 accuracy after removing systematic bias, 5.2
    identification ~80% at 2 s).
    """

    wobble: float = math.radians(0.8)
    wobble_tau: float = 0.5
    tremor: float = math.radians(0.3)
    tremor_tau: float = 0.05
    white: float = math.radians(0.05)

    def __post_init__(self) -> None:
        for name in ("wobble", "wobble_tau", "tremor", "tremor_tau", "white"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if self.white <= 0.0 and self.tremor <= 0.0 and self.wobble <= 0.0:
            raise ValueError("PointingNoise: at least one noise term must be > 0")

    def covariance(self, times: ArrayLike) -> NDArray[np.float64]:
        """Covariance (N,N), radians^2, of one tangent component of the pointing error."""
        t = np.asarray(times, dtype=float).reshape(-1)
        if not np.all(np.isfinite(t)):
            raise ValueError("times contains non-finite values")
        dt = np.abs(t[:, None] - t[None, :])
        k = np.diag(np.full(len(t), self.white**2))
        for std, tau in ((self.wobble, self.wobble_tau), (self.tremor, self.tremor_tau)):
            if std > 0.0:
                k += std**2 * (np.exp(-dt / tau) if tau > 0.0 else (dt == 0.0))
        return k

    def cholesky(self, times: ArrayLike) -> NDArray[np.float64]:
        """Lower Cholesky factor of covariance(times), for refine_correlated."""
        k = self.covariance(times)
        # Rays closer in time than the resolution make K singular without a white floor.
        k[np.diag_indices_from(k)] += 1e-12
        return np.linalg.cholesky(k)


def _tangent_basis(d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(horizontal, up) unit vectors perpendicular to each ray: smooth along a pointing sequence,
    unlike _perpendicular_basis, so correlated errors stay correlated component by component."""
    up = np.array([0.0, 0.0, 1.0])
    e1 = np.cross(up, d)
    norm = np.linalg.norm(e1, axis=1)
    vertical = norm < 1e-6  # pointing straight up or down: any horizontal axis will do
    e1[vertical] = np.cross(np.array([1.0, 0.0, 0.0]), d[vertical])
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    return e1, np.cross(d, e1)


def refine_correlated(
    times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    points: ArrayLike,
    start: Estimate,
    noise: PointingNoise | None = None,
    *,
    chol: NDArray[np.float64] | None = None,
    max_iter: int = 30,
) -> Estimate:
    """Refine T_hr by generalised least squares under correlated pointing noise.

    Minimises r^T K^-1 r over [tx, ty, tz, yaw], where r stacks the two gnomonic (tangent)
    components of each ray-point error and K is one component's covariance over the rays'
    `times` under `noise` (default PointingNoise()); `chol` may pass K's Cholesky factor
    (PointingNoise.cholesky) when several fits share the times. Levenberg-Marquardt with the
    analytic Jacobian, from `start` (a localize() result: the right basin). Returns the refined
    estimate with `residual` its mean angle, the start's uncertainty, and `score` =
    (r^T K^-1 r / 2 + log det K) / N, the negative log-likelihood per sample and component (up to
    a constant; smaller is better), so fits over different ray sets still compare. Used to rank
    candidate robots (identify_lagged): see PointingNoise for why.
    """
    noise = PointingNoise() if noise is None else noise
    o, d, p = _validate(origins, directions, points)
    n = len(o)
    t = np.asarray(times, dtype=float).reshape(-1)
    if len(t) != n:
        raise ValueError(f"times has {len(t)} entries for {n} rays")
    if chol is None:
        chol = noise.cholesky(t)
    chol = np.asarray(chol, dtype=float)
    if chol.shape != (n, n):
        raise ValueError(f"chol must be ({n}, {n}) for {n} rays, got {chol.shape}")
    log_det = 2.0 * float(np.sum(np.log(np.diag(chol))))
    e1, e2 = _tangent_basis(d)

    def evaluate(x: NDArray[np.float64], jac: bool) -> tuple[float, NDArray, NDArray | None]:
        c, s = math.cos(x[3]), math.sin(x[3])
        rp = np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]])
        q = rp + x[:3] - o
        depth = np.einsum("ij,ij->i", q, d)
        if np.any(depth <= 1e-9):
            return math.inf, np.zeros(0), None  # a point behind the eyes: not this basin
        a = np.einsum("ij,ij->i", q, e1) / depth
        b = np.einsum("ij,ij->i", q, e2) / depth
        cols = [a, b]
        if jac:
            dq_dyaw = np.column_stack([-rp[:, 1], rp[:, 0], np.zeros(n)])
            for comp, e in ((a, e1), (b, e2)):
                g = (e - comp[:, None] * d) / depth[:, None]  # d comp / d q, (n,3)
                cols.extend([g[:, 0], g[:, 1], g[:, 2], np.einsum("ij,ij->i", g, dq_dyaw)])
        w = _solve_triangular(chol, np.column_stack(cols), lower=True, check_finite=False)
        r = np.concatenate([w[:, 0], w[:, 1]])
        jmat = np.vstack([w[:, 2:6], w[:, 6:10]]) if jac else None
        return float(r @ r), r, jmat

    x = np.array(start.params, dtype=float)
    f, r, jmat = evaluate(x, True)
    if not math.isfinite(f):
        raise ValueError("start has robot positions behind the eyes: not a localize() result")
    lam, it = 1e-3, 0
    while it < max_iter:
        it += 1
        assert jmat is not None
        h, g = jmat.T @ jmat, jmat.T @ r
        improved = converged = False
        while lam < 1e10:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -g)
            f_new, r_new, j_new = evaluate(x + step, True)
            if f_new < f:
                improved = True
                converged = f - f_new <= 1e-12 * max(f, 1e-300) or np.max(np.abs(step)) < 1e-10
                x, f, r, jmat = x + step, f_new, r_new, j_new
                lam = max(lam / 10.0, 1e-9)
                break
            lam *= 10.0
        if not improved or converged:
            break
    x[3] = _wrap(float(x[3]))
    residual = mean_angle(o, d, p @ _rz(x[3]).T + x[:3])
    return Estimate(
        float(x[3]),
        x[:3].copy(),
        residual,
        start.uncertainty,
        n,
        start.degenerate,
        start.iterations + it,
        (f / 2.0 + log_det) / n,
    )


# ------------------------------------------------------------------------------------------------
# Online use
# ------------------------------------------------------------------------------------------------


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return a


class OnlineLocalizer:
    """Buffers rays and robot poses and re-estimates T_hr as data arrives (pure: timestamps are
    arguments).

    Each ray is paired with the robot position linearly interpolated at the ray's timestamp (minus
    the arm's lag, when `lags` has more than one value: the best lag is then estimated too, from
    windows of at least `min_lag_window` s, see localize_lagged). Rays
    newer than the last pose wait for it; rays older than the first pose, or falling in a pose gap
    longer than `max_pose_gap`, are not used. Only rays of the last `window` seconds are kept (at
    most `max_pairs`). `estimate(t)` warm-starts from the previous estimate.

    `good_enough` holds when the latest estimate has residual < `residual_threshold` (radians,
    10 degrees by default as in the thesis author's implementation) and uncertainty (metres: the
    1-sigma horizontal error of the user's position as the robot would compute it, see Estimate)
    < `uncertainty_bound`, from at least `min_pairs` pairs spanning at least `min_duration` s.
    On the benchmark's simulated sessions (sigma 0.005) with `lags=DEFAULT_LAGS` and the 0.15 m
    default bound, that is reached after ~4 s (median) with a median head error of ~0.3 m.
    """

    def __init__(
        self,
        window: float = 10.0,
        *,
        max_pairs: int = 1000,
        residual_threshold: float = _DEFAULT_THRESHOLD,
        uncertainty_bound: float = 0.15,
        min_pairs: int = 25,
        min_duration: float = 1.0,
        max_pose_gap: float = 0.5,
        lags: Iterable[float] = (0.0,),
        min_lag_window: float = MIN_LAG_WINDOW,
    ) -> None:
        if window <= 0 or max_pairs < 3:
            raise ValueError("window must be > 0 and max_pairs >= 3")
        self.window = float(window)
        self.max_pairs = int(max_pairs)
        self.residual_threshold = float(residual_threshold)
        self.uncertainty_bound = float(uncertainty_bound)
        self.min_pairs = max(int(min_pairs), 3)
        self.min_duration = float(min_duration)
        self.max_pose_gap = float(max_pose_gap)
        self.lags = tuple(sorted(float(x) for x in lags)) or (0.0,)
        self.min_lag_window = float(min_lag_window)
        self._rays: deque[tuple[float, NDArray[np.float64], NDArray[np.float64]]] = deque(
            maxlen=self.max_pairs
        )
        self._poses: deque[tuple[float, NDArray[np.float64]]] = deque()
        self._last: Estimate | None = None
        self._lag = 0.0
        self._duration = 0.0
        self._dirty = False

    # -- input -------------------------------------------------------------------------------
    def add_ray(self, t: float, origin: ArrayLike, direction: ArrayLike) -> None:
        """A pointing ray in {H} at time t (seconds)."""
        o, d = _vec3(origin, "origin"), _vec3(direction, "direction")
        norm = float(np.linalg.norm(d))
        if norm < 1e-12:
            raise ValueError("direction must be non-zero")
        self._rays.append((float(t), o, d / norm))
        self._dirty = True

    def add_pose(self, t: float, position: ArrayLike) -> None:
        """The robot's position in its frame {R} at time t; out-of-order poses are ignored."""
        t = float(t)
        p = _vec3(position, "position")
        if self._poses and t <= self._poses[-1][0]:
            log.debug("ignoring out-of-order pose at %.3f", t)
            return
        self._poses.append((t, p))
        # Keep what a ray of the window (or an older buffered one) could need, lag included.
        oldest = min(self._rays[0][0], t - self.window) if self._rays else t - self.window
        horizon = oldest - self.lags[-1] - self.max_pose_gap
        while len(self._poses) > 2 and self._poses[1][0] < horizon:
            self._poses.popleft()
        self._dirty = True

    def _trim(self, t: float) -> None:
        while self._rays and self._rays[0][0] < t - self.window:
            self._rays.popleft()
            self._dirty = True

    def pairs(
        self, lag: float = 0.0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The pairable (times, origins, directions, robot positions) at `lag`, as arrays."""
        if not self._rays or not self._poses:
            empty = np.zeros((0, 3))
            return np.zeros(0), empty, empty.copy(), empty.copy()
        tr = np.fromiter((r[0] for r in self._rays), float, len(self._rays))
        tp = np.fromiter((q[0] for q in self._poses), float, len(self._poses))
        pp = np.array([q[1] for q in self._poses])
        valid, pts = pair_by_time(tr, tp, pp, lag, self.max_pose_gap)
        o = np.array([r[1] for r in self._rays])[valid]
        d = np.array([r[2] for r in self._rays])[valid]
        return tr[valid], o, d, pts

    @property
    def n_pairs(self) -> int:
        """Number of rays currently paired with a robot position (at zero lag)."""
        return len(self.pairs()[0])

    # -- output ------------------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate | None:
        """Re-estimate from the rays of the last `window` seconds before t; None if too few."""
        self._trim(t)
        if not self._dirty:
            return self._last
        self._dirty = False
        tr, o, d, p = self.pairs(0.0)
        if len(self.lags) > 1 and len(tr) >= self.min_pairs:
            tp = np.fromiter((q[0] for q in self._poses), float, len(self._poses))
            pp = np.array([q[1] for q in self._poses])
            est, self._lag = localize_lagged(
                tr, o, d, tp, pp, self.lags, self.max_pose_gap, self._last, self.min_lag_window
            )
            n = est.n
        else:
            n = len(tr)
            est = None
            if n >= self.min_pairs:
                est = _solve(_Problem(*_validate(o, d, p)), self._warm())
        self._duration = float(tr[-1] - tr[0]) if len(tr) > 1 else 0.0
        if est is None or n < self.min_pairs:
            self._last = None
            return None
        self._last = est
        return est

    def _warm(self) -> NDArray[np.float64] | None:
        return None if self._last is None else self._last.params

    @property
    def last(self) -> Estimate | None:
        """The most recent estimate, if any."""
        return self._last

    @property
    def lag(self) -> float:
        """The arm's lag (s) behind the robot that the latest estimate used."""
        return self._lag

    @property
    def duration(self) -> float:
        """Time span (s) of the pairs the latest estimate used."""
        return self._duration

    def is_good_enough(self, est: Estimate | None) -> bool:
        """Whether `est` (from this buffer) passes the residual, uncertainty and size tests."""
        return (
            est is not None
            and not est.degenerate
            and est.n >= self.min_pairs
            and self._duration >= self.min_duration
            and est.residual < self.residual_threshold
            and est.uncertainty < self.uncertainty_bound
        )

    @property
    def good_enough(self) -> bool:
        """Whether the latest estimate is good enough to act on."""
        return self.is_good_enough(self._last)

    def reset(self) -> None:
        """Drop all buffered data and the last estimate."""
        self._rays.clear()
        self._poses.clear()
        self._last = None
        self._lag = 0.0
        self._duration = 0.0
        self._dirty = False


@dataclass(frozen=True)
class Identification:
    """Ranking of candidate robots by residual, and the decision if one is clear."""

    ranking: list[tuple[str, Estimate]]
    chosen: str | None
    reason: str


class MultiLocalizer:
    """One OnlineLocalizer per candidate robot, all fed the same rays (thesis 5.2, online).

    A robot is chosen when its estimate is good enough (see OnlineLocalizer) and its residual is
    clearly below the runner-up's: runner-up >= `separation` x best AND runner-up - best >=
    `min_margin` (radians). With a single candidate only the good-enough test applies.

    Passing `lags=DEFAULT_LAGS` (an OnlineLocalizer option) makes every candidate estimate the
    arm's lag too, which separates candidates better offline (see identify_lagged); it is not
    the default because in the simulated landing scenario the lagged frames brought the
    diagonal passes ~0.1 m closer to the user.

    With `noise` (a PointingNoise), the chosen robot's estimate is refined once, when it is
    chosen, by refine_correlated on its buffered pairs (one fit, milliseconds, so it can run in
    the 50 Hz loop; ranking every candidate that way at every check would not). Off by default
    in the engine (loc_noise_model): on the simulated identify scenario (10 seeds) the median
    head error is 0.23 m with or without it, as that person's noise is not the benchmark's.
    """

    def __init__(
        self,
        names: Iterable[str] = (),
        *,
        separation: float = 1.5,
        min_margin: float = math.radians(0.5),
        noise: PointingNoise | None = None,
        **online_kwargs: object,
    ) -> None:
        self.separation = float(separation)
        self.min_margin = float(min_margin)
        self.noise = noise
        self._kwargs = online_kwargs
        self._robots: dict[str, OnlineLocalizer] = {}
        for name in names:
            self.add_robot(name)

    @property
    def names(self) -> list[str]:
        """Candidate robot names."""
        return list(self._robots)

    def add_robot(self, name: str) -> None:
        """Start tracking a candidate (its buffer starts empty)."""
        if name not in self._robots:
            self._robots[name] = OnlineLocalizer(**self._kwargs)

    def remove_robot(self, name: str) -> None:
        """Stop tracking a candidate."""
        self._robots.pop(name, None)

    def localizer(self, name: str) -> OnlineLocalizer:
        """The per-robot online localizer."""
        return self._robots[name]

    def add_ray(self, t: float, origin: ArrayLike, direction: ArrayLike) -> None:
        """One ray, shared by every candidate."""
        for loc in self._robots.values():
            loc.add_ray(t, origin, direction)

    def add_pose(self, name: str, t: float, position: ArrayLike) -> None:
        """A pose of one candidate robot in its own frame."""
        self._robots[name].add_pose(t, position)

    def estimate(self, t: float) -> Identification:
        """Re-estimate every candidate and decide whether one is clearly the followed robot."""
        ranking = []
        for name, loc in self._robots.items():
            est = loc.estimate(t)
            if est is not None:
                ranking.append((name, est))
        ranking.sort(key=lambda item: item[1].residual)
        if not ranking:
            return Identification([], None, "not enough data")
        if len(ranking) < len(self._robots):
            return Identification(ranking, None, "waiting for data from every candidate")
        name, best = ranking[0]
        if not self._robots[name].is_good_enough(best):
            return Identification(ranking, None, "best candidate not good enough yet")
        if len(ranking) > 1:
            runner = ranking[1][1].residual
            if runner < self.separation * best.residual or runner - best.residual < self.min_margin:
                return Identification(ranking, None, "candidates not clearly separated")
        if self.noise is not None:
            ranking[0] = (name, self._refine(self._robots[name], best))
        return Identification(ranking, name, "ok")

    def _refine(self, loc: OnlineLocalizer, est: Estimate) -> Estimate:
        """The chosen estimate refined under the pointing-noise model (unchanged if it fails)."""
        assert self.noise is not None
        tr, o, d, p = loc.pairs(loc.lag)
        if len(tr) < 3:
            return est
        try:
            return refine_correlated(tr, o, d, p, est, self.noise)
        except (ValueError, np.linalg.LinAlgError) as exc:
            log.warning("correlated refinement skipped: %s", exc)
            return est

    def reset(self) -> None:
        """Reset every candidate's buffer."""
        for loc in self._robots.values():
            loc.reset()
