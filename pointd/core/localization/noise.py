"""The pointing-noise model: correlated, anisotropic ray errors, and the GLS refinement that
ranks and polishes estimates by likelihood instead of the plain mean angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular as _solve_triangular

from pointd.core.localization.solver import Estimate, _rz, _validate, _wrap, mean_angle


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
