"""Compiled contact kernel: rolling curve, sliding regions, forces and a Heun step (model.md 5-9).

Why one numba module: the boundary searches run at every right-hand-side evaluation, thousands of
times per simulated second; interpreted numpy is 100-400x too slow (see benchmarks/). Everything
here works on flat float arrays so the Python side (``plant.py``) owns all state and can copy it.

Array contracts
---------------
``p``    parameters, indices ``P_*`` below (built by ``TyreParameters.to_array``).
``y``    ``[t, psi, Omega, q_L]``.
``H``    history, shape (5, capacity): rows t, psi, Omega, q_L, dq_L/dt at accepted steps, in time
         order; ``n`` rows are valid. Before ``t_start`` the history is zero (rectilinear past).
``mem``  boundaries of the previous step (``M_*``): warm starts and the split rear region's
         nearest-point rule (model.md 9.3), so it is part of the plant state.
``W``    scratch, shape (5, maxpts): rolling-curve nodes X, Q, S=dq/dx, cumulative integrals.
``out``  outputs, indices ``O_*``.
Status codes returned: 0 ok, 1 rolling curve does not reach the rear edge (|psi| too large),
2 non-monotone material flow, 3 history too short, 4 non-finite state.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# parameter layout
P_A, P_L, P_J, P_K, P_B, P_SIG, P_FZ, P_MU0, P_MU, P_BT, P_V, P_CS, P_C0, P_DAMP, P_SPLIT, P_NTAU = range(16)
# derived constants (filled by prepare): c_s / k, and the edge coefficient magnitude K sig (a + sig) e^{-a/sig}
P_KC, P_CEDGE = 16, 17
# the graded search grid (model.md 9.5) and the exponentials of its nodes, also filled by prepare: the
# grid is the same for every search, so its exponentials are computed once, not at every scan
NGRID = 128                    # nodes u_k = U_LO GROW^k, k < NGRID (u reaches 2 km: beyond any patch)
P_GRID = 18                    # u_k
P_GRID_EF = P_GRID + NGRID     # exp((a - u_k) / sig): the front residual's exponential at d = u_k
P_GRID_ER = P_GRID + 2 * NGRID  # exp(-(-a + u_k) / sig): the rear residual's at x_R = -a + u_k
NPAR = P_GRID + 3 * NGRID
# memory layout
M_DL, M_ER, M_E2, M_SO, M_FULL, M_HAVE = range(6)
NMEM = 6
# output layout
(O_F, O_M, O_XL, O_XR, O_XR2, O_FULL, O_FK, O_MK, O_QA, O_QMA, O_NRES, O_PSI, O_OM, O_QL) = range(14)
NOUT = 14

STATUS_TEXT = {
    0: "ok",
    1: "rolling curve does not reach the rear edge within 3 transit times (|psi| too large)",
    2: "material flow through the patch is not monotone (|psi| too large)",
    3: "delay history is shorter than the patch transit time",
    4: "non-finite state",
}

EVENT_SUBSTEPS = 16  # sub-steps of a step that meets a force jump in full sliding (advance)
U_LO = 1e-9      # first spacing of the graded boundary search [m] (model.md 9.5)
GROW = 1.25      # ratio of the graded grid
TOL_ABS = 1e-14  # boundary tolerance [m]
TOL_REL = 1e-10

_GL_X = np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)])
_GL_W = np.array([5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0])


def max_points(n_patch: int) -> int:
    """Rolling-curve nodes to allocate: three transits (the rear transit reaches ~1.6)."""
    return 3 * int(n_patch) + 6


@njit(cache=True)
def prepare(p):
    """Fill the derived constants of p (once per parameter set: they do not depend on V).

    Computed with the very operations the residuals used to repeat at every evaluation, so the values
    are the same to the last bit."""
    a = p[P_A]
    sig = p[P_SIG]
    p[P_KC] = p[P_CS] / p[P_K]
    p[P_CEDGE] = p[P_KC] * sig * (a + sig) * math.exp(-a / sig)
    u = U_LO
    for k in range(NGRID):
        p[P_GRID + k] = u
        p[P_GRID_EF + k] = math.exp((a - u) / sig)
        x = -a + 0.0 + u
        p[P_GRID_ER + k] = math.exp(-x / sig)
        u = u * GROW


# ----------------------------------------------------------------------------------------------
# rolling (pure sticking) curve, model.md section 6
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _q_l_rate(psi, om, ql, p):
    """Leading-point ODE (model.md 5.1)."""
    V = p[P_V]
    return V * math.sin(psi) + (p[P_L] - p[P_A]) * om + ql / p[P_SIG] * (ql * om - V * math.cos(psi))


@njit(cache=True)
def rolling_curve(y, H, n, t_start, p, W):
    """Fill W[0:3] with the rolling curve's nodes x, q, dq/dx from x=a down to x=-a.

    Returns (number of nodes m, status). The current (stage) state is the history's newest point.
    """
    a = p[P_A]
    l = p[P_L]
    V = p[P_V]
    dtau = 2.0 * a / V / p[P_NTAU]
    t, psi, om, ql = y[0], y[1], y[2], y[3]
    qld = _q_l_rate(psi, om, ql, p)
    sp = math.sin(psi)
    cp = math.cos(psi)
    X = W[0]
    Q = W[1]
    S = W[2]
    maxpts = W.shape[1]
    t_last = H[0, n - 1]
    idx = n - 2
    for j in range(maxpts):
        tau = j * dtau
        s = t - tau
        if j == 0:
            hp, ho, hq, hd = psi, om, ql, qld
        elif s >= t_last:
            # between the newest stored sample and the stage state
            w = (s - t_last) / (t - t_last)
            hp = H[1, n - 1] + w * (psi - H[1, n - 1])
            ho = H[2, n - 1] + w * (om - H[2, n - 1])
            hq = H[3, n - 1] + w * (ql - H[3, n - 1])
            hd = H[4, n - 1] + w * (qld - H[4, n - 1])
        elif s < t_start:
            hp, ho, hq, hd = 0.0, 0.0, 0.0, 0.0
        else:
            while idx > 0 and H[0, idx] > s:
                idx -= 1
            if H[0, idx] > s:
                return 0, 3
            t0 = H[0, idx]
            w = (s - t0) / (H[0, idx + 1] - t0)
            hp = H[1, idx] + w * (H[1, idx + 1] - H[1, idx])
            ho = H[2, idx] + w * (H[2, idx + 1] - H[2, idx])
            hq = H[3, idx] + w * (H[3, idx + 1] - H[3, idx])
            hd = H[4, idx] + w * (H[4, idx + 1] - H[4, idx])
        d = psi - hp
        sd = math.sin(d)
        cd = math.cos(d)
        x = l - V * tau * cp + (a - l) * cd + hq * sd
        q = V * tau * sp - (a - l) * sd + hq * cd
        dq = V * sp - (a - l) * cd * ho - hd * cd - hq * sd * ho
        dx = -V * cp - (a - l) * sd * ho - hd * sd + hq * cd * ho
        if dx >= 0.0 or (j > 0 and x >= X[j - 1]):
            return 0, 2
        X[j] = x
        Q[j] = q
        S[j] = dq / dx
        if j > 0 and x <= -a:
            qe, se, _ = _herm(X[j - 1], Q[j - 1], S[j - 1], x, q, S[j], -a)
            X[j] = -a
            Q[j] = qe
            S[j] = se
            return j + 1, 0
    return 0, 1


@njit(cache=True, inline='always')
def _herm(xa, qa, sa, xb, qb, sb, x):
    """Cubic Hermite value, slope and curvature at x on the interval between two nodes."""
    hx = xb - xa
    u = (x - xa) / hx
    u2 = u * u
    u3 = u2 * u
    q = (2 * u3 - 3 * u2 + 1) * qa + (u3 - 2 * u2 + u) * hx * sa + (-2 * u3 + 3 * u2) * qb + (u3 - u2) * hx * sb
    dq = ((6 * u2 - 6 * u) * qa + (3 * u2 - 4 * u + 1) * hx * sa + (-6 * u2 + 6 * u) * qb
          + (3 * u2 - 2 * u) * hx * sb) / hx
    ddq = ((12 * u - 6) * qa + (6 * u - 4) * hx * sa + (-12 * u + 6) * qb + (6 * u - 2) * hx * sb) / (hx * hx)
    return q, dq, ddq


@njit(cache=True)
def _locate(X, m, x):
    """Index j with X[j] >= x >= X[j+1] (X decreasing)."""
    lo = 0
    hi = m - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if X[mid] >= x:
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True, inline='always')
def _locate_from(X, m, x, j):
    """The index :func:`_locate` gives, found by walking from a hint j: a search's evaluations move little
    from one to the next, so this is one or two comparisons instead of a bisection (X strictly decreasing)."""
    if j > m - 2:
        j = m - 2
    if j < 0:
        j = 0
    while j < m - 2 and X[j + 1] >= x:
        j += 1
    while j > 0 and X[j] < x:
        j -= 1
    return j


@njit(cache=True)
def _rolling_at(W, m, x):
    j = _locate(W[0], m, x)
    return _herm(W[0, j], W[1, j], W[2, j], W[0, j + 1], W[1, j + 1], W[2, j + 1], x)


@njit(cache=True, inline='always')
def _rolling_at_hint(W, m, x, cnt):
    """:func:`_rolling_at` with the segment hint in cnt[1] (kept up to date)."""
    j = _locate_from(W[0], m, x, cnt[1])
    cnt[1] = j
    return _herm(W[0, j], W[1, j], W[2, j], W[0, j + 1], W[1, j + 1], W[2, j + 1], x)


@njit(cache=True)
def _seg_rolling(W, j, lo, hi):
    """Integrals of q and x q of the Hermite interpolant of interval j over [lo, hi] (exact)."""
    half = 0.5 * (hi - lo)
    mid = 0.5 * (hi + lo)
    i0 = 0.0
    i1 = 0.0
    for g in range(3):
        x = mid + half * _GL_X[g]
        q, _, _ = _herm(W[0, j], W[1, j], W[2, j], W[0, j + 1], W[1, j + 1], W[2, j + 1], x)
        i0 += _GL_W[g] * q
        i1 += _GL_W[g] * x * q
    return i0 * half, i1 * half


@njit(cache=True)
def _cumulate(W, m):
    """W[3][j], W[4][j] = integrals of q, x q of the rolling curve from X[j] up to a."""
    W[3, 0] = 0.0
    W[4, 0] = 0.0
    for j in range(m - 1):
        i0, i1 = _seg_rolling(W, j, W[0, j + 1], W[0, j])
        W[3, j + 1] = W[3, j] + i0
        W[4, j + 1] = W[4, j] + i1


@njit(cache=True)
def _rolling_integral_from(W, m, x):
    """Integrals of q and x q of the rolling curve over [x, a]."""
    j = _locate(W[0], m, x)
    i0, i1 = _seg_rolling(W, j, x, W[0, j])
    return W[3, j] + i0, W[4, j] + i1


# ----------------------------------------------------------------------------------------------
# sliding regions, model.md 9.2-9.4 (closed forms, q_r and q_r' only)
# ----------------------------------------------------------------------------------------------
@njit(cache=True, inline='always')
def _front_res(W, m, p, d, s, cnt):
    """No-kink residual at x_L = a - d of a front region of sign s, divided by d (kills x_L = a)."""
    x = p[P_A] - d
    return _front_res_e(W, m, p, d, s, cnt, x, math.exp(x / p[P_SIG]))


@njit(cache=True, inline='always')
def _front_res_e(W, m, p, d, s, cnt, x, ex):
    """:func:`_front_res` at x = a - d given ex = exp(x / sig) (a grid node's is tabled)."""
    a = p[P_A]
    sig = p[P_SIG]
    K = p[P_KC]
    q, qp, _ = _rolling_at_hint(W, m, x, cnt)
    A = -s * p[P_CEDGE]
    qs_p = (2.0 * A * ex - q + s * K * (x * x - a * a + 2 * sig * sig)) / sig + 2.0 * s * K * x
    return (qs_p - qp) / d


@njit(cache=True, inline='always')
def _rear_res(W, m, p, x, s, B, cnt):
    """No-kink residual at x_R = x of the rear region touching the sticking part (sign s, coeff B)."""
    return _rear_res_e(W, m, p, x, s, B, cnt, math.exp(-x / p[P_SIG]))


@njit(cache=True, inline='always')
def _rear_res_e(W, m, p, x, s, B, cnt, ex):
    """:func:`_rear_res` given ex = exp(-x / sig) (a grid node's is tabled)."""
    a = p[P_A]
    sig = p[P_SIG]
    K = p[P_KC]
    q, qp, _ = _rolling_at_hint(W, m, x, cnt)
    qs_p = (q - 2.0 * B * ex - s * K * (x * x - a * a + 2 * sig * sig)) / sig + 2.0 * s * K * x
    return qs_p - qp


@njit(cache=True)
def _b_edge(p, s):
    """B (rear) or -A (front) fixed by the no-kink condition with the relaxation zone."""
    return -s * p[P_CEDGE]


@njit(cache=True)
def _split_coeffs(p, s_o, x2):
    """(alpha, beta): q_outer - q_inner = alpha e^{x/s} + beta e^{-x/s} + 2 s_o K P(x), zero with slope at x2."""
    a = p[P_A]
    sig = p[P_SIG]
    K = p[P_KC]
    P2 = 2.0 * s_o * K * (x2 * x2 - a * a + 2 * sig * sig)
    dP2 = 4.0 * s_o * K * x2
    alpha = -0.5 * (P2 + sig * dP2) * math.exp(-x2 / sig)
    beta = -0.5 * (P2 - sig * dP2) * math.exp(x2 / sig)
    return alpha, beta


@njit(cache=True)
def _residual(kind, W, m, p, u, s, B, base, cnt):
    """kind 0: front at d=u; kind 1: rear at x_R = -a + base + u."""
    if kind == 0:
        return _front_res(W, m, p, u, s, cnt)
    return _rear_res(W, m, p, -p[P_A] + base + u, s, B, cnt)


@njit(cache=True)
def _residual_at_node(kind, W, m, p, k, s, B, cnt):
    """:func:`_residual` at the grid node u_k with base 0, its exponential taken from the table."""
    u = p[P_GRID + k]
    if kind == 0:
        return _front_res_e(W, m, p, u, s, cnt, p[P_A] - u, p[P_GRID_EF + k])
    return _rear_res_e(W, m, p, -p[P_A] + 0.0 + u, s, B, cnt, p[P_GRID_ER + k])


@njit(cache=True)
def _refine(kind, W, m, p, s, B, base, lo, flo, hi, fhi, cnt):
    """Illinois regula falsi on a sign-changing bracket."""
    side = 0
    for _ in range(200):
        if hi - lo <= TOL_ABS + TOL_REL * hi:
            break
        x = (lo * fhi - hi * flo) / (fhi - flo)
        if not (lo < x < hi):
            x = 0.5 * (lo + hi)
        fx = _residual(kind, W, m, p, x, s, B, base, cnt)
        cnt[0] += 1
        if fx == 0.0:
            return x
        if (fx > 0) == (fhi > 0):
            hi, fhi = x, fx
            if side == -1:
                flo *= 0.5
            side = -1
        else:
            lo, flo = x, fx
            if side == 1:
                fhi *= 0.5
            side = 1
    return 0.5 * (lo + hi)


@njit(cache=True)
def _first_root(kind, W, m, p, s, B, base, f0_sign, u_hi, u_prev, cnt):
    """First root in (0, u_hi] of the residual, whose sign at 0+ is f0_sign; -1 if none.

    Warm start: a bracket around the previous root; otherwise a geometrically graded scan from
    U_LO (model.md 9.5). A root below U_LO is reported as U_LO/2 (a region thinner than 1 nm).
    """
    if u_hi <= U_LO:
        return -1.0
    on_grid = base == 0.0  # the scan's nodes are the tabled grid's
    if on_grid:
        flo = _residual_at_node(kind, W, m, p, 0, s, B, cnt)
    else:
        flo = _residual(kind, W, m, p, U_LO, s, B, base, cnt)
    cnt[0] += 1
    if flo == 0.0:
        return U_LO
    if (flo > 0) != (f0_sign > 0):
        return 0.5 * U_LO
    if u_prev > 1.1 * U_LO:
        for widen in (1.02, 1.2):
            u1 = max(u_prev / widen, U_LO)
            u2 = min(u_prev * widen, u_hi)
            if u2 <= u1:
                continue
            f1 = _residual(kind, W, m, p, u1, s, B, base, cnt)
            f2 = _residual(kind, W, m, p, u2, s, B, base, cnt)
            cnt[0] += 2
            if (f1 > 0) == (flo > 0) and (f2 > 0) != (f1 > 0):
                return _refine(kind, W, m, p, s, B, base, u1, f1, u2, f2, cnt)
    lo = U_LO
    k = 0  # lo is the grid node u_k
    while lo < u_hi:
        k += 1
        if on_grid and k < NGRID and p[P_GRID + k] <= u_hi:
            hi = p[P_GRID + k]
            fhi = _residual_at_node(kind, W, m, p, k, s, B, cnt)
        else:
            hi = min(lo * GROW, u_hi)
            fhi = _residual(kind, W, m, p, hi, s, B, base, cnt)
        cnt[0] += 1
        if (fhi > 0) != (flo > 0) or fhi == 0.0:
            return _refine(kind, W, m, p, s, B, base, lo, flo, hi, fhi, cnt)
        lo, flo = hi, fhi
    return -1.0


@njit(cache=True)
def _split_res(W, m, p, s_o, eR, e2, cnt):
    a = p[P_A]
    alpha, beta = _split_coeffs(p, s_o, -a + e2)
    return _rear_res(W, m, p, -a + eR, -s_o, _b_edge(p, s_o) - beta, cnt)


@njit(cache=True)
def _split_point(W, m, p, s_o, kappa, e_max, mem, cnt):
    """Admissible point (e_R, e_2) of the split zero curve nearest the previous boundaries (model.md 9.3).

    Distances from the rear edge: e_R = x_R + a, e_2 = x_R2 + a. Admissible means e_2 < e_R < e_max,
    where e_max = x_L + a (a sticking region must remain). The previous split point is projected onto
    the curve (Gauss-Newton) and finished exactly on it below e_max; if that point is not admissible,
    or there is no previous split point of this outer sign (restart after full sliding, a single-region
    step or a sign change), the curve's diagonal point is taken: the single region of the outer sign.
    Returns (e_R, e_2); e_2 == e_R means the single region; (-1, -1) if neither is admissible.
    """
    a = p[P_A]
    if mem[M_HAVE] > 0 and mem[M_SO] == s_o and mem[M_E2] <= mem[M_ER] < e_max:
        zx, zy = mem[M_ER], mem[M_E2]
        x, yv = zx, zy
        ok = True
        for _ in range(12):
            g0 = _split_res(W, m, p, s_o, x, yv, cnt)
            dlt = max(1e-10, 1e-6 * x)
            gx = (_split_res(W, m, p, s_o, x + dlt, yv, cnt) - g0) / dlt
            gy = (_split_res(W, m, p, s_o, x, yv - dlt, cnt) - g0) / (-dlt)
            cnt[0] += 3
            nrm = gx * gx + gy * gy
            if not nrm > 0.0:
                break
            lam = (g0 + gx * (zx - x) + gy * (zy - yv)) / nrm
            nx = zx - lam * gx
            ny = zy - lam * gy
            if ny < 0.0:
                ny = 0.0
            if nx <= ny or nx >= e_max:
                ok = False
                break
            done = abs(nx - x) + abs(ny - yv) < 1e-13
            x, yv = nx, ny
            if done:
                break
        if ok:
            # finish exactly on the curve: first root in e_R above the chosen e_2, below e_max
            alpha, beta = _split_coeffs(p, s_o, -a + yv)
            B_i = _b_edge(p, s_o) - beta
            f0 = _rear_res(W, m, p, -a + yv, -s_o, B_i, cnt)
            u = _first_root(1, W, m, p, -s_o, B_i, yv, f0, e_max - yv, x - yv, cnt)
            if u > 0:
                return yv + u, yv
    e_o = _first_root(1, W, m, p, s_o, _b_edge(p, s_o), 0.0, kappa, e_max, mem[M_ER], cnt)
    if e_o < 0:
        return -1.0, -1.0
    return e_o, e_o


@njit(cache=True)
def _seg_sliding(A, B, s, K, p, x0, x1):
    """Integrals of q_s = A e^{x/sig} + B e^{-x/sig} + s K (x^2 - a^2 + 2 sig^2) and x q_s on [x0, x1]."""
    a = p[P_A]
    sig = p[P_SIG]
    C = 2 * sig * sig - a * a
    e0, e1 = math.exp(x0 / sig), math.exp(x1 / sig)
    m0, m1 = 1.0 / e0, 1.0 / e1
    i0 = A * sig * (e1 - e0) - B * sig * (m1 - m0) + s * K * ((x1**3 - x0**3) / 3 + C * (x1 - x0))
    i1 = (A * sig * (e1 * (x1 - sig) - e0 * (x0 - sig)) - B * sig * (m1 * (x1 + sig) - m0 * (x0 + sig))
          + s * K * ((x1**4 - x0**4) / 4 + C * (x1 * x1 - x0 * x0) / 2))
    return i0, i1


@njit(cache=True)
def _q_sliding(A, B, s, K, p, x):
    a = p[P_A]
    sig = p[P_SIG]
    return A * math.exp(x / sig) + B * math.exp(-x / sig) + s * K * (x * x - a * a + 2 * sig * sig)


@njit(cache=True)
def _sgn(v):
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


@njit(cache=True)
def contact(y, H, n, t_start, p, W, mem, update_mem, out):
    """Tyre force and moment at the (stage) state y; boundaries and diagnostics into out."""
    a = p[P_A]
    l = p[P_L]
    k = p[P_K]
    sig = p[P_SIG]
    V = p[P_V]
    K = p[P_KC]
    psi, om, ql = y[1], y[2], y[3]
    m, status = rolling_curve(y, H, n, t_start, p, W)
    if status != 0:
        return status
    cnt = np.zeros(2, np.int64)  # residual evaluations, the searches' segment hint
    nan = math.nan
    # --- rear edge: kink weight and edge load of the rolling solution -------------------------
    q_e, qp_e, qpp_e = _herm(W[0, m - 2], W[1, m - 2], W[2, m - 2], W[0, m - 1], W[1, m - 1], W[2, m - 1], -a)
    kappa = q_e / sig - qp_e
    P_kink = -k * sig * sig * kappa
    pr_e = k * sig * sig * qpp_e - k * q_e
    s_o = _sgn(P_kink)
    if s_o == 0.0:
        s_o = _sgn(pr_e)
    s_i = _sgn(pr_e)
    # --- front edge first: its region does not depend on the rear (model.md 9.5 step 2) --------
    q_a, qp_a, qpp_a = _herm(W[0, 0], W[1, 0], W[2, 0], W[0, 1], W[1, 1], W[2, 1], a)
    s_L = _sgn(k * sig * sig * qpp_a - k * q_a)
    dL = 0.0
    full = False
    if s_L != 0.0:
        dL = _first_root(0, W, m, p, s_L, 0.0, 0.0, s_L, 2 * a, mem[M_DL], cnt)
        full = dL < 0
    # --- rear edge: only admissible boundaries, x_R < x_L (model.md 9.3, 9.5 step 3) ------------
    e_max = 2 * a - max(dL, 0.0)
    cnt[1] = m - 2  # the rear searches start at the rear edge
    eR = 0.0
    e2 = -1.0
    if not full and s_o != 0.0:
        if p[P_SPLIT] > 0 and s_i != 0.0 and s_i != s_o:
            eR, e2 = _split_point(W, m, p, s_o, kappa, e_max, mem, cnt)
            if eR < 0:
                full = True
            elif e2 >= eR:
                e2 = -1.0
        else:
            eR = _first_root(1, W, m, p, s_o, _b_edge(p, s_o), 0.0, kappa, e_max, mem[M_ER], cnt)
            full = eR < 0
    # --- assemble ----------------------------------------------------------------------------
    if full:
        s = -_sgn(V * math.sin(psi) + l * om)
        Af = -s * p[P_CEDGE]
        Fk = -s * p[P_MU] * p[P_FZ]
        Mk = 0.0
        q_front = _q_sliding(Af, Af, s, K, p, a)
        q_rear = _q_sliding(Af, Af, s, K, p, -a)
        x_L = nan
        x_R = nan
        x_R2 = nan
    else:
        _cumulate(W, m)  # the rolling curve's integrals: needed only here, not in full sliding
        x_L = a - dL
        x_R = -a + eR
        I0s, I1s = _rolling_integral_from(W, m, x_R)
        J0s, J1s = _rolling_integral_from(W, m, x_L)
        I0 = I0s - J0s
        I1 = I1s - J1s
        q_front = q_a
        if dL > 0.0:
            A_L = _b_edge(p, s_L)
            qr, _, _ = _rolling_at(W, m, x_L)
            B_L = math.exp(x_L / sig) * (qr - A_L * math.exp(x_L / sig) - s_L * K * (x_L * x_L - a * a + 2 * sig * sig))
            i0, i1 = _seg_sliding(A_L, B_L, s_L, K, p, x_L, a)
            I0 += i0
            I1 += i1
            q_front = _q_sliding(A_L, B_L, s_L, K, p, a)
        q_rear = q_e
        x_R2 = nan
        if eR > 0.0:
            qr, _, _ = _rolling_at(W, m, x_R)
            if e2 >= 0.0:
                x2 = -a + e2
                alpha, beta = _split_coeffs(p, s_o, x2)
                B_i = _b_edge(p, s_o) - beta
                A_i = math.exp(-x_R / sig) * (qr - B_i * math.exp(-x_R / sig)
                                              - s_i * K * (x_R * x_R - a * a + 2 * sig * sig))
                i0, i1 = _seg_sliding(A_i, B_i, s_i, K, p, x2, x_R)
                I0 += i0
                I1 += i1
                A_o = A_i + alpha
                B_o = _b_edge(p, s_o)
                i0, i1 = _seg_sliding(A_o, B_o, s_o, K, p, -a, x2)
                I0 += i0
                I1 += i1
                q_rear = _q_sliding(A_o, B_o, s_o, K, p, -a)
                x_R2 = x2
            else:
                B_r = _b_edge(p, s_o)
                A_r = math.exp(-x_R / sig) * (qr - B_r * math.exp(-x_R / sig)
                                              - s_o * K * (x_R * x_R - a * a + 2 * sig * sig))
                i0, i1 = _seg_sliding(A_r, B_r, s_o, K, p, -a, x_R)
                I0 += i0
                I1 += i1
                q_rear = _q_sliding(A_r, B_r, s_o, K, p, -a)
        else:
            x_R = nan
        if dL <= 0.0:
            x_L = nan
        Fk = k * (I0 + sig * q_front + sig * q_rear)
        Mk = k * (I1 + sig * (a + sig) * (q_front - q_rear))
    # --- damping (model.md 8): eq. 11 on the patch, relaxation zones by option ------------------
    b = p[P_B]
    opt = int(p[P_DAMP])
    Fb = 0.0
    Mb = 0.0
    if opt != 4 and b > 0.0:
        sp = math.sin(psi)
        cp = math.cos(psi)
        Fb = b * (2 * a * V * sp + 2 * a * l * om)
        Mb = -2.0 / 3.0 * b * a**3 * om
        qdot_rear = V * sp + (l + a) * om - (-V * cp + q_e * om) * qp_e
        if opt == 0:
            Ff = b * sig * (V * sp + (l - a) * om + ql * ql * om / sig)
            Fr = b * sig * (qdot_rear - V * cp * q_e / sig)
        elif opt == 1:
            Ff = b * sig * (V * sp + (l - a) * om)
            Fr = b * sig * (V * sp + (l + a) * om)
        elif opt == 3:
            Ff = b * sig * _q_l_rate(psi, om, ql, p)
            Fr = b * sig * qdot_rear
        else:
            Ff = 0.0
            Fr = 0.0
        Fb += Ff + Fr
        Mb += (a + sig) * (Ff - Fr)
    out[O_F] = Fk + Fb
    out[O_M] = Mk + Mb
    out[O_FK] = Fk
    out[O_MK] = Mk
    out[O_XL] = x_L
    out[O_XR] = x_R
    out[O_XR2] = x_R2
    out[O_FULL] = 1.0 if full else 0.0
    out[O_QA] = q_front
    out[O_QMA] = q_rear
    out[O_NRES] = cnt[0]
    out[O_PSI] = psi
    out[O_OM] = om
    out[O_QL] = ql
    if update_mem:
        if full:
            mem[M_HAVE] = 0.0
            mem[M_FULL] = 1.0
        else:
            mem[M_FULL] = 0.0
            mem[M_DL] = dL
            mem[M_ER] = eR
            mem[M_E2] = e2 if e2 >= 0.0 else eR
            mem[M_SO] = s_o
            mem[M_HAVE] = 1.0 if eR > 0.0 else 0.0
    return 0


@njit(cache=True)
def _rates(y, p, m_ctrl, out, f):
    """State rates at y from the contact forces already in out."""
    f[0] = y[2]
    f[1] = (-p[P_BT] * y[2] - p[P_L] * out[O_F] + out[O_M] + m_ctrl) / p[P_J]
    f[2] = _q_l_rate(y[1], y[2], y[3], p)


@njit(cache=True)
def _rhs(y, H, n, t_start, p, W, mem, update_mem, m_ctrl, out, f):
    status = contact(y, H, n, t_start, p, W, mem, update_mem, out)
    if status != 0:
        return status
    _rates(y, p, m_ctrl, out, f)
    return 0


@njit(cache=True)
def _heun(y, H, n, t_start, p, W, mem, h, m_ctrl, out, f0, f1, ys, ready, pend, out0, mem1):
    """One Heun step of size h from y (in place). The stage state joins the history virtually as its
    newest point H[:, n]; nothing is stored. Returns (status, full sliding at y, full sliding at the stage).

    ready: out already holds the contact at y and pend the memory its evaluation leaves (the very call
    stage 0 would make), so stage 0 takes them instead of evaluating again. Stage 0's contact and the
    memory it leaves are kept in out0 and mem1 (a step redone in sub-steps starts with them)."""
    if ready:
        mem[:] = pend
        _rates(y, p, m_ctrl, out, f0)
    else:
        st = _rhs(y, H, n, t_start, p, W, mem, True, m_ctrl, out, f0)
        if st != 0:
            return st, False, False
    out0[:] = out
    mem1[:] = mem
    full0 = out[O_FULL] > 0.5
    ys[0] = y[0] + h
    for i in range(3):
        ys[i + 1] = y[i + 1] + h * f0[i]
    H[0, n] = ys[0]
    for i in range(3):
        H[i + 1, n] = ys[i + 1]
    H[4, n] = _q_l_rate(ys[1], ys[2], ys[3], p)

    st = _rhs(ys, H, n + 1, t_start, p, W, mem, False, m_ctrl, out, f1)
    if st != 0:
        return st, full0, False
    full1 = out[O_FULL] > 0.5
    y[0] = ys[0]
    for i in range(3):
        y[i + 1] = y[i + 1] + 0.5 * h * (f0[i] + f1[i])
    return 0, full0, full1


@njit(cache=True)
def _slip(y, p):
    """Patch-averaged slip velocity V sin(psi) + l Omega: its sign is the Coulomb force's in full sliding."""
    return p[P_V] * math.sin(y[1]) + p[P_L] * y[2]


@njit(cache=True)
def advance(y, H, n, t_start, p, W, mem, h, nsteps, m_ctrl, out, pend, ready):
    """nsteps Heun steps of size h; appends each accepted state to H. Returns (n, status, ready).

    Heun (explicit trapezoid, order 2): with h equal to the tau spacing both stages fall on
    stored history samples, so no interpolation error enters at constant step. Full sliding has two
    force jumps of up to 2 mu F_z inside a step (the Coulomb sign reversal and the return to partial
    sliding); a step that starts in full sliding and meets one of them is redone in EVENT_SUBSTEPS
    equal sub-steps (only the step's end joins the history), which locates the jump to h/EVENT_SUBSTEPS
    instead of h (model.md 11).

    The contact at the final state is evaluated before returning (the next step's first stage, exactly:
    same state, history and memory), into out, with the memory it leaves in pend; the returned ready
    says so. A caller passes ready back unchanged only if nothing (state, history, parameters) changed
    since: then the outputs at the step's end cost nothing and the next step's first stage is not
    evaluated twice.
    """
    f0 = np.empty(3)
    f1 = np.empty(3)
    ys = np.empty(4)
    y0 = np.empty(4)
    mem0 = np.empty(mem.shape[0])
    mem1 = np.empty(mem.shape[0])
    out0 = np.empty(out.shape[0])
    for _ in range(nsteps):
        y0[:] = y
        mem0[:] = mem
        st, full0, full1 = _heun(y, H, n, t_start, p, W, mem, h, m_ctrl, out, f0, f1, ys, ready, pend, out0,
                                 mem1)
        if st != 0:
            return n, st, False
        ready = False
        event = full0 and (not full1 or _slip(y0, p) * _slip(ys, p) < 0.0)
        if event:
            # the first sub-step's first stage is the step's own (same state, history, memory): reuse it
            y[:] = y0
            mem[:] = mem0
            out[:] = out0
            pend[:] = mem1
            hs = h / EVENT_SUBSTEPS
            for k in range(EVENT_SUBSTEPS):
                st, _, _ = _heun(y, H, n, t_start, p, W, mem, hs, m_ctrl, out, f0, f1, ys, k == 0, pend, out0,
                                 mem1)
                if st != 0:
                    return n, st, False
            y[0] = y0[0] + h  # keep the history on its uniform grid
        if not (math.isfinite(y[1]) and math.isfinite(y[2]) and math.isfinite(y[3])):
            return n, 4, False
        H[0, n] = y[0]
        for i in range(3):
            H[i + 1, n] = y[i + 1]
        H[4, n] = _q_l_rate(y[1], y[2], y[3], p)

        n += 1
    if nsteps > 0 or not ready:
        pend[:] = mem
        ready = contact(y, H, n, t_start, p, W, pend, True, out) == 0
    return n, 0, ready
