"""Relative localization from motion and robot identification (thesis 4.4, 5.2).

The user follows a moving robot with their arm; every pointing ray (origin, direction) in the
user frame {H} is paired with the robot's position in its odometry frame {R}. We estimate the
4-DoF transform T_hr (p_H = Rz(yaw) p_R + t) that minimises the thesis objective (eq. 4.6):
the mean unsigned angle between each ray and the line from its origin to the transformed point.

Why not the thesis's BFGS from a zero guess: that objective has wrong local minima as soon as the
robot's yaw or origin is far from the user's, so the solve here is global, then exact:

1. Global initialisation in closed form. The squared point-to-line distance is quadratic in
   (t, cos yaw, sin yaw); t is eliminated exactly (Schur complement), leaving a degree-2
   trigonometric polynomial in yaw whose minima are found by a dense scan plus Newton steps. Each
   minimum is a candidate (a planar trajectory always has a mirror candidate, the points behind the
   eyes, which the angle objective then rejects). Two re-weighted rounds (1/range^2, then the L1
   weights) make the closed form approximate the angular objective.
2. Exact polish: Gauss-Newton on the gnomonic (tangent-plane) residuals with an analytic Jacobian,
   iteratively re-weighted so its fixed point is a stationary point of sum(angle) itself, with a
   backtracking line search on the true mean angle.

Everything is pure and deterministic; the online classes take timestamps as arguments.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dposv as _dposv

log = logging.getLogger(__name__)

__all__ = [
    "Estimate",
    "Identification",
    "MultiLocalizer",
    "OnlineLocalizer",
    "identify",
    "localize",
    "mean_angle",
]

_EPS_E = 1e-12  # floor on the tangent residual |e| (radians)
_KINK = 0.05  # pairs with |e| below this x the mean use the majorising curvature
_SCAN = np.linspace(-math.pi, math.pi, 180, endpoint=False)
_SCAN_CS = np.stack([np.cos(_SCAN), np.sin(_SCAN)])
_PREV = np.roll(np.arange(len(_SCAN)), 1)
_NEXT = np.roll(np.arange(len(_SCAN)), -1)
_DEFAULT_THRESHOLD = math.radians(10.0)
_DEPTHS = 0.5 * 2.0 ** np.arange(0.0, 5.5, 0.5)  # m, 0.5-16: pinned mean depths of starts
_WIDE_SEARCH_UNCERTAINTY = 0.75  # m: above this the window is ambiguous, search wider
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
    it (T_hr^-1 of the user's origin): the expected value of the thesis's head-position error
    metric. It comes from the Gauss-Newton covariance of the angular residuals, inflated for their
    autocorrelation (arm lag and tremor make neighbouring samples far from independent); it is
    `inf` when the geometry does not constrain the transform (`degenerate`).
    """

    yaw: float
    translation: NDArray[np.float64]
    residual: float
    uncertainty: float = math.inf
    n: int = 0
    degenerate: bool = False
    iterations: int = 0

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
        self.md = _design(d, o, p)
        self.kk = self.m2.T @ self.m2  # sum |perp_i|^2 = y^T kk y
        m2r = self.m2.reshape(n, 2, 6)
        self.kflat = np.einsum("nka,nkb->nab", m2r, m2r).reshape(n, 36)  # K_i = M_i^T M_i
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

    def _far_model(
        self, y: NDArray[np.float64], chain: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Gradient of sum(angle) and a positive semi-definite metric (Gauss-Newton of the
        chordal residual v/|v| - d), valid when points lie behind the eyes."""
        perp = (self.m2 @ y).reshape(-1, 2)
        along = self.md @ y
        s = np.maximum(np.hypot(perp[:, 0], perp[:, 1]), _EPS_E)
        rho2 = s * s + along * along
        dperp = perp * (along / (s * rho2))[:, None]  # d angle / d perp
        dalong = -s / rho2  # d angle / d along
        m2r = self.m2.reshape(-1, 2, 6)
        g_y = np.einsum("nk,nka->a", dperp, m2r) + dalong @ self.md
        # Chordal metric: (I - vh vh^T) / |v|^2 in the ray's local frame (perp, along).
        vloc = np.concatenate([m2r, self.md[:, None, :]], axis=1)  # (N, 3, 6) dv_local / dy
        vh = np.column_stack([perp, along]) / np.sqrt(rho2)[:, None]
        proj = vloc - vh[:, :, None] * np.einsum("nk,nka->na", vh, vloc)[:, None, :]
        proj /= np.sqrt(rho2)[:, None, None]
        p2 = proj.reshape(-1, 6) @ chain
        return g_y @ chain, p2.T @ p2

    def _newton_model(
        self, e: NDArray[np.float64], along: NDArray[np.float64], y: NDArray[np.float64],
        chain: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Gradient, exact Hessian and its PSD Gauss-Newton part of sum(atan|e_i|), in x.

        Derivatives are taken in y, where e_i = M_i y / (m_i . y) is rational, then chained."""
        m2r = self.m2.reshape(-1, 2, 6)
        md = self.md
        inv = 1.0 / along
        r2 = e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1]
        r = np.sqrt(np.maximum(r2, _EPS_E * _EPS_E))
        r2p = 1.0 + r2
        a = 1.0 / (r * r2p)  # phi'(r) / r for phi = atan
        b = -2.0 * r / (r2p * r2p)  # phi''(r)
        # With D_i = de_i/dy = (M_i - e_i m_i^T) / den_i: D_i^T e_i = (M_i^T e_i - r^2 m_i) / den.
        me = np.einsum("nk,nka->na", e, m2r)
        je = (me / r[:, None] - r[:, None] * md) * inv[:, None]  # dr/dy per pair
        q = je / r2p[:, None]  # d phi / dy per pair
        g_y = q.sum(axis=0)
        # Gauss-Newton part: sum D^T [a (I - eh eh^T) + b eh eh^T] D; the a-part is PSD. With
        # K_i = M_i^T M_i precomputed, sum w D^T D = sum w (K - me m^T - m me^T + r^2 m m^T).
        w = a * inv * inv
        cross = (me * w[:, None]).T @ md
        h_gn = (
            (w @ self.kflat).reshape(6, 6)
            - cross
            - cross.T
            + (md * (w * r2)[:, None]).T @ md
            - (je * a[:, None]).T @ je
        )
        # Pairs near the kink of |e| at 0 get the isotropic IRLS curvature a I in the fallback
        # (a majoriser): the exact model, linear along eh there, overshoots through the kink.
        kink = r < _KINK * (r.sum() / len(r))
        h_psd = h_gn + (je[kink] * a[kink, None]).T @ je[kink]
        # Second derivatives of the rational e: -(q m^T + m q^T) / den per pair.
        qm = (q * inv[:, None]).T @ md
        h_full = chain.T @ (h_gn + (je * b[:, None]).T @ je - qm - qm.T) @ chain
        h_full[3, 3] -= y[3] * g_y[3] + y[4] * g_y[4]  # d2y/dyaw2 = -(cos, sin)
        return g_y @ chain, h_full, chain.T @ h_psd @ chain

    def polish(
        self, x: NDArray[np.float64], max_iter: int = 50, tol: float = 1e-8
    ) -> tuple[NDArray[np.float64], float, int]:
        """Minimise the mean angle from x: Newton's method on the exact Hessian (made positive
        definite where it is not) with backtracking; Levenberg-Marquardt on its Gauss-Newton part
        when that fails, and on the chordal metric while points are behind the eyes."""
        n = len(self.md)
        f, e, along, y = self._state(x)
        mu = 0.0
        it = 0
        for it in range(1, max_iter + 1):
            chain = np.zeros((6, 4))  # dy/dx
            chain[0, 0] = chain[1, 1] = chain[2, 2] = 1.0
            chain[3, 3], chain[4, 3] = -y[4], y[3]
            if e is None:
                g, h_psd = self._far_model(y, chain)
                h_full = None
            else:
                g, h_full, h_psd = self._newton_model(e, along, y, chain)
            accepted = newton = False
            if h_full is not None and mu == 0.0:
                # Newton; where the Hessian is indefinite, its eigenvalues are made positive
                # (|lambda|, floored): curvature the Gauss-Newton part lacks matters here, as the
                # L1-like objective's second-order terms do not vanish at the optimum.
                _, step, info = _dposv(h_full, -g)
                newton = info == 0
                if not newton:
                    lam, vec = np.linalg.eigh(h_full)
                    lam = np.maximum(np.abs(lam), 1e-8 * float(np.abs(lam).max()) + 1e-300)
                    step = -(vec @ ((vec.T @ g) / lam))
                for _ in range(4):  # backtracking
                    if not np.all(np.isfinite(step)):
                        break
                    state = self._state(x + step)
                    if state[0] <= f:
                        accepted = True
                        break
                    step = 0.5 * step
                    newton = False
            if not accepted:
                diag = np.diag(h_psd).copy() + 1e-12 * float(np.abs(h_psd).max()) + 1e-300
                for _ in range(12):  # Levenberg-Marquardt on the PSD part
                    mu = max(mu, 1e-6)
                    _, step, info = _dposv(h_psd + np.diag(mu * diag), -g)
                    if info == 0 and np.all(np.isfinite(step)):
                        state = self._state(x + step)
                        if state[0] <= f:
                            accepted = True
                            break
                    mu *= 10.0
            if not accepted:
                break
            # Converged when an undamped Newton step predicts (Newton decrement) or achieves a
            # negligible decrease; damped steps say nothing about convergence.
            decrement = -0.5 * float(g @ step)
            done = (
                newton
                and (
                    decrement <= tol * f * n
                    or f - state[0] <= tol * f
                    or float(np.max(np.abs(step))) < 1e-9
                )
            ) or f - state[0] <= 1e-3 * tol * f  # stalled (e.g. pinned at a kink)
            x = x + step
            f, e, along, y = state
            mu = 0.0 if mu <= 1e-5 else mu * 0.1
            if done and e is not None:
                break
        x[3] = _wrap(x[3])
        return x, f, it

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


def identify(
    origins: ArrayLike,
    directions: ArrayLike,
    candidates: Mapping[str, ArrayLike],
) -> list[tuple[str, Estimate]]:
    """Localize one set of rays against each candidate robot's positions (thesis 5.2).

    Returns (name, estimate) pairs sorted by residual, smallest first: the first is the robot the
    user most likely followed.
    """
    if not candidates:
        raise ValueError("no candidate robots")
    ranked = [(name, localize(origins, directions, pts)) for name, pts in candidates.items()]
    ranked.sort(key=lambda item: item[1].residual)
    return ranked


# ------------------------------------------------------------------------------------------------
# Online use
# ------------------------------------------------------------------------------------------------


@dataclass
class _Pairs:
    t: deque[float] = field(default_factory=deque)
    origin: deque[NDArray[np.float64]] = field(default_factory=deque)
    direction: deque[NDArray[np.float64]] = field(default_factory=deque)
    point: deque[NDArray[np.float64]] = field(default_factory=deque)

    def append(
        self,
        t: float,
        origin: NDArray[np.float64],
        direction: NDArray[np.float64],
        point: NDArray[np.float64],
    ) -> None:
        self.t.append(t)
        self.origin.append(origin)
        self.direction.append(direction)
        self.point.append(point)

    def popleft(self) -> None:
        self.t.popleft()
        self.origin.popleft()
        self.direction.popleft()
        self.point.popleft()

    def clear(self) -> None:
        for q in (self.t, self.origin, self.direction, self.point):
            q.clear()

    def __len__(self) -> int:
        return len(self.t)


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return a


class OnlineLocalizer:
    """Buffers time-synchronised ray/robot-position pairs and re-estimates T_hr as data arrives.

    Each ray waits until a robot pose newer than it exists, then is paired with the robot position
    linearly interpolated at the ray's timestamp (rays older than the first pose, or falling in a
    pose gap longer than `max_pose_gap`, are dropped). Only pairs in the last `window` seconds are
    kept (at most `max_pairs`). `estimate(t)` warm-starts from the previous estimate.

    `good_enough` holds when the latest estimate has residual < `residual_threshold` (radians,
    10 degrees by default as in the thesis author's implementation), uncertainty (metres, see
    Estimate) < `uncertainty_bound`, at least `min_pairs` pairs over at least `min_duration` s.
    """

    def __init__(
        self,
        window: float = 10.0,
        *,
        max_pairs: int = 1000,
        residual_threshold: float = _DEFAULT_THRESHOLD,
        uncertainty_bound: float = 0.3,
        min_pairs: int = 25,
        min_duration: float = 1.0,
        max_pose_gap: float = 0.5,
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
        self._poses: deque[tuple[float, NDArray[np.float64]]] = deque()
        self._rays: deque[tuple[float, NDArray[np.float64], NDArray[np.float64]]] = deque()
        self._pairs = _Pairs()
        self._last: Estimate | None = None
        self._dirty = False

    # -- input -------------------------------------------------------------------------------
    def add_ray(self, t: float, origin: ArrayLike, direction: ArrayLike) -> None:
        """A pointing ray in {H} at time t (seconds)."""
        o, d = _vec3(origin, "origin"), _vec3(direction, "direction")
        norm = float(np.linalg.norm(d))
        if norm < 1e-12:
            raise ValueError("direction must be non-zero")
        self._rays.append((float(t), o, d / norm))
        self._pair()

    def add_pose(self, t: float, position: ArrayLike) -> None:
        """The robot's position in its frame {R} at time t; poses must arrive in time order."""
        t = float(t)
        if self._poses and t <= self._poses[-1][0]:
            log.debug("ignoring out-of-order pose at %.3f", t)
            return
        self._poses.append((t, _vec3(position, "position")))
        self._pair()

    def _pair(self) -> None:
        if not self._poses:
            return
        last_t = self._poses[-1][0]
        while self._rays and self._rays[0][0] <= last_t:
            t, o, d = self._rays.popleft()
            p = self._interpolate(t)
            if p is not None:
                self._pairs.append(t, o, d, p)
                self._dirty = True
                if len(self._pairs) > self.max_pairs:
                    self._pairs.popleft()
        # Keep only the poses still needed to bracket waiting or future rays.
        while len(self._poses) > 2 and self._poses[1][0] < min(
            self._rays[0][0] if self._rays else last_t, last_t
        ):
            self._poses.popleft()
        horizon = last_t - self.window
        while self._rays and self._rays[0][0] < horizon:  # should not happen; bounded anyway
            self._rays.popleft()

    def _interpolate(self, t: float) -> NDArray[np.float64] | None:
        poses = self._poses
        if t < poses[0][0]:
            return None
        for i in range(len(poses) - 1, 0, -1):
            t0, p0 = poses[i - 1]
            t1, p1 = poses[i]
            if t0 <= t <= t1:
                if t1 - t0 > self.max_pose_gap:
                    return None
                a = (t - t0) / (t1 - t0)
                return p0 + a * (p1 - p0)
        if t == poses[-1][0]:
            return poses[-1][1].copy()
        return None

    # -- output ------------------------------------------------------------------------------
    @property
    def n_pairs(self) -> int:
        """Number of buffered pairs."""
        return len(self._pairs)

    def pairs(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The buffered (origins, directions, points) as (N,3) arrays."""
        if not self._pairs:
            empty = np.zeros((0, 3))
            return empty, empty.copy(), empty.copy()
        return (
            np.array(self._pairs.origin),
            np.array(self._pairs.direction),
            np.array(self._pairs.point),
        )

    def _trim(self, t: float) -> None:
        while self._pairs and self._pairs.t[0] < t - self.window:
            self._pairs.popleft()
            self._dirty = True

    def estimate(self, t: float) -> Estimate | None:
        """Re-estimate from the pairs of the last `window` seconds before t; None if too few."""
        self._trim(t)
        if len(self._pairs) < self.min_pairs:
            self._last = None
            return None
        if not self._dirty and self._last is not None:
            return self._last
        o, d, p = self.pairs()
        est = _solve(_Problem(o, d, p), None if self._last is None else self._last.params)
        self._last = est
        self._dirty = False
        return est

    @property
    def last(self) -> Estimate | None:
        """The most recent estimate, if any."""
        return self._last

    @property
    def duration(self) -> float:
        """Time span of the buffered pairs, seconds."""
        return self._pairs.t[-1] - self._pairs.t[0] if len(self._pairs) > 1 else 0.0

    def is_good_enough(self, est: Estimate | None) -> bool:
        """Whether `est` (from this buffer) passes the residual, uncertainty and size tests."""
        return (
            est is not None
            and not est.degenerate
            and est.n >= self.min_pairs
            and self.duration >= self.min_duration
            and est.residual < self.residual_threshold
            and est.uncertainty < self.uncertainty_bound
        )

    @property
    def good_enough(self) -> bool:
        """Whether the latest estimate is good enough to act on."""
        return self.is_good_enough(self._last)

    def reset(self) -> None:
        """Drop all buffered data and the last estimate."""
        self._poses.clear()
        self._rays.clear()
        self._pairs.clear()
        self._last = None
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
    """

    def __init__(
        self,
        names: Iterable[str] = (),
        *,
        separation: float = 1.5,
        min_margin: float = math.radians(1.0),
        **online_kwargs: float,
    ) -> None:
        self.separation = float(separation)
        self.min_margin = float(min_margin)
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
        return Identification(ranking, name, "ok")

    def reset(self) -> None:
        """Reset every candidate's buffer."""
        for loc in self._robots.values():
            loc.reset()
