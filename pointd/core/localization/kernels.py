"""The numba kernels of the exact polish (Newton on the summed angle, see solver): compiled once,
cached on disk; with a few hundred pairs numpy's per-call overhead would otherwise dominate.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_njit = njit(cache=True)

_EPS_E = 1e-12  # floor on the tangent residual |e| (radians)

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
