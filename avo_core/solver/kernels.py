"""Compiled (numba) kernels of the structured linear algebra, one particle at a time, and of
the Stein sum of CSVTO's iteration on that path (``sq_dists``, ``stein_sum``: one problem at a time).

Called by ``avo_core.solver.structured`` and ``csvto`` on the CPU, on numpy views of torch tensors.
Every kernel takes the particle (or problem) range [j0, j1) it works on and releases the GIL, so that
``banded._run_split`` runs slices of the particles on separate threads. The layout is the
solver's knot-major one: ``(T, M, ...)`` with M = all particles. Read ``structured`` for the
mathematics; the names here follow it:

    vals (T, M, nnz):    the declared nonzeros of the Jacobian [cur | prev] of every knot, row
                         by row (compressed rows): row r's entries are vals[..., ptr[r]:ptr[r+1]]
    ptr (m + 1,), col (nnz,): where each row's entries start, and the column of each entry in
                         [x_t (nv) | x_{t-1}[cols] (p)] (the coupled columns of the previous knot)
    pos (nv,):           a knot's columns in factor order, the p coupled ones last (from q = nv - p)
    mid (m,), fpos (nnz,): a row's x_t entries come first, in factor order (ptr[r] to mid[r]), then
                         its x_{t-1} ones; fpos is each entry's factor position (``Pattern``)
    G (T, M, nv, nv):    lower Cholesky factors of the Schur complements of K (factor order)
    Y (T, M, p, nv):     L[t, t-1]^T restricted to the coupled columns (Y[0] unused)

Compiled on first use and cached beside the module (numba ``cache=True``).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# Reassociation lets the compiler vectorise the dot products (their order is then the
# compiler's, fixed for a given build); no assumption about NaN or infinity is made, so a
# non-finite entry still fails the factorisation.
_FAST = {"reassoc", "contract", "nsz", "arcp"}
_jit = nb.njit(cache=True, nogil=True, fastmath=_FAST)


@_jit
def _cholesky(S: np.ndarray) -> bool:
    """Lower Cholesky factor of S in place (lower triangle read and written); False when a
    pivot is not positive (or not finite)."""
    n = S.shape[0]
    for j in range(n):
        Sj = S[j]
        s = Sj[j]
        for k in range(j):
            s -= Sj[k] * Sj[k]
        if not (s > 0.0) or not np.isfinite(s):
            return False
        d = math.sqrt(s)
        Sj[j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            Si = S[i]
            s = Si[j]
            for k in range(j):
                s -= Si[k] * Sj[k]
            Si[j] = s * inv
    return True


@_jit
def factor(vals, dinv, ptr, mid, fpos, q, G, Y, ok, j0, j1):  # type: ignore[no-untyped-def]
    """Factorise K = I + J^T D^{-1} J (block tridiagonal over knots) for particles [j0, j1).

    mid, fpos: the Pattern's (a row's x_t entries first, in factor order, from ptr[r] to mid[r],
    then its x_{t-1} entries). ok[j] is set False where a pivot is not positive; that
    particle's G and Y are then unusable (the caller refactorises it with more regularisation).
    """
    T = vals.shape[0]
    m = ptr.shape[0] - 1
    nv = G.shape[-1]
    p = Y.shape[-2]
    for j in range(j0, j1):
        for t in range(T):
            Gt = G[t, j]
            for a in range(nv):
                for b in range(a + 1):
                    Gt[a, b] = 0.0
                Gt[a, a] = 1.0
            Yt = Y[t, j]
            for a in range(p):
                for b in range(nv):
                    Yt[a, b] = 0.0
        # K's blocks, row by row of J: x_t x_t (cur cur), x_{t-1} x_{t-1} (prev prev, into the
        # previous knot's block) and x_t x_{t-1} (cur prev: the coupling Kp_t^T, kept in Y for now).
        # Entries in factor order, so an entry's pairs with those before it are all lower.
        for t in range(T):
            Gt = G[t, j]
            Yt = Y[t, j]
            v = vals[t, j]
            for r in range(m):
                wr = dinv[t, j, r]
                e0 = ptr[r]
                em = mid[r]
                for ea in range(e0, em):
                    va = wr * v[ea]
                    if va == 0.0:
                        continue
                    Ga = Gt[fpos[ea]]
                    for eb in range(e0, ea + 1):
                        Ga[fpos[eb]] += va * v[eb]
                if t == 0:
                    continue
                Gp = G[t - 1, j]
                for ea in range(em, ptr[r + 1]):
                    va = wr * v[ea]
                    if va == 0.0:
                        continue
                    pa = fpos[ea]
                    Ya = Yt[pa - q]
                    for eb in range(e0, em):
                        Ya[fpos[eb]] += va * v[eb]
                    Ga = Gp[pa]
                    for eb in range(em, ea + 1):
                        Ga[fpos[eb]] += va * v[eb]
        good = True
        for t in range(T):
            Gt = G[t, j]
            if t > 0:
                # Y_t^T = G22^{-1} Kp_t^T, G22 = the previous factor's coupled (trailing) block,
                # by forward substitution on whole rows; then K_tt - Y_t Y_t^T, row updates.
                Gp = G[t - 1, j]
                Yt = Y[t, j]
                for b in range(p):
                    yb = Yt[b]
                    gb = Gp[q + b]
                    for k in range(b):
                        g = gb[q + k]
                        yk = Yt[k]
                        for i in range(nv):
                            yb[i] -= g * yk[i]
                    inv = 1.0 / gb[q + b]
                    for i in range(nv):
                        yb[i] *= inv
                # Four rows of Y at a time: a quarter of the passes over G's lower triangle
                # (the factorisation 1.05x on the turn problem).
                k0 = 0
                while k0 + 4 <= p:
                    y0, y1, y2, y3 = Yt[k0], Yt[k0 + 1], Yt[k0 + 2], Yt[k0 + 3]
                    for a in range(nv):
                        v0, v1, v2, v3 = y0[a], y1[a], y2[a], y3[a]
                        if v0 == 0.0 and v1 == 0.0 and v2 == 0.0 and v3 == 0.0:
                            continue  # Y is sparse (about 60 % filled on the turn problem)
                        Ga = Gt[a]
                        for b in range(a + 1):
                            Ga[b] -= v0 * y0[b] + v1 * y1[b] + v2 * y2[b] + v3 * y3[b]
                    k0 += 4
                for k in range(k0, p):
                    yk = Yt[k]
                    for a in range(nv):
                        v = yk[a]
                        if v == 0.0:
                            continue
                        Ga = Gt[a]
                        for b in range(a + 1):
                            Ga[b] -= v * yk[b]
            if not _cholesky(Gt):
                good = False
                break
        ok[j] = good


@_jit
def ksolve(G, Y, pos, q, b, out, j0, j1):  # type: ignore[no-untyped-def]
    """out = K^{-1} b for b (T, M, nv, K) (original column order), particles [j0, j1)."""
    T, _, nv, K = b.shape
    p = Y.shape[-2]
    w = np.empty((T, K, nv), dtype=b.dtype)  # one right-hand side per row, factor order
    rd = np.empty((T, nv))  # 1 / the diagonals: a multiplication, not a division, in the sweeps' chain
    for j in range(j0, j1):
        for t in range(T):
            for i in range(nv):
                rd[t, i] = 1.0 / G[t, j, i, i]
        for t in range(T):
            for i in range(nv):
                pi = pos[i]
                for c in range(K):
                    w[t, c, pi] = b[t, j, i, c]
        for t in range(T):  # forward: y_t = G_t^{-1} (b_t - Y_t y_{t-1}[q:])
            Gt = G[t, j]
            for c in range(K):
                y = w[t, c]
                if t > 0:
                    Yt = Y[t, j]
                    yp = w[t - 1, c]
                    for a in range(p):
                        v = yp[q + a]
                        ya = Yt[a]
                        for i in range(nv):
                            y[i] -= v * ya[i]
                for i in range(nv):
                    Gi = Gt[i]
                    s = y[i]
                    for k in range(i):
                        s -= Gi[k] * y[k]
                    y[i] = s * rd[t, i]
        for t in range(T - 1, -1, -1):  # backward: u_t = G_t^{-T} (y_t - [0; Y_{t+1}^T u_{t+1}])
            Gt = G[t, j]
            for c in range(K):
                u = w[t, c]
                if t < T - 1:
                    Yn = Y[t + 1, j]
                    un = w[t + 1, c]
                    for a in range(p):
                        ya = Yn[a]
                        s = 0.0
                        for i in range(nv):
                            s += ya[i] * un[i]
                        u[q + a] -= s
                for i in range(nv - 1, -1, -1):
                    Gi = Gt[i]
                    ui = u[i] * rd[t, i]
                    u[i] = ui
                    for k in range(i):
                        u[k] -= ui * Gi[k]
        for t in range(T):
            for i in range(nv):
                pi = pos[i]
                for c in range(K):
                    out[t, j, i, c] = w[t, c, pi]


@_jit
def ksolve4(G, Y, pos, q, b, out, j0, j1):  # type: ignore[no-untyped-def]
    """``ksolve`` four right-hand sides at a time (the last group padded with zeros), for many
    columns: each step of the sweeps is one four-wide operation instead of four dot products
    (1.15x at 10 columns on this machine; the dot products are faster below 4)."""
    T, _, nv, K = b.shape
    p = Y.shape[-2]
    w = np.zeros((T, nv, 4), dtype=b.dtype)  # four right-hand sides per row, factor order
    rd = np.empty((T, nv))  # 1 / the diagonals (as in ksolve)
    for j in range(j0, j1):
        for t in range(T):
            for i in range(nv):
                rd[t, i] = 1.0 / G[t, j, i, i]
        for c0 in range(0, K, 4):
            nc = min(4, K - c0)
            for t in range(T):
                for i in range(nv):
                    pi = pos[i]
                    for c in range(4):
                        w[t, pi, c] = b[t, j, i, c0 + c] if c < nc else 0.0
            for t in range(T):  # forward: y_t = G_t^{-1} (b_t - Y_t y_{t-1}[q:])
                Gt = G[t, j]
                if t > 0:
                    Yt = Y[t, j]
                    for a in range(p):
                        x0, x1, x2, x3 = (
                            w[t - 1, q + a, 0],
                            w[t - 1, q + a, 1],
                            w[t - 1, q + a, 2],
                            w[t - 1, q + a, 3],
                        )
                        for i in range(nv):
                            v = Yt[a, i]
                            w[t, i, 0] -= v * x0
                            w[t, i, 1] -= v * x1
                            w[t, i, 2] -= v * x2
                            w[t, i, 3] -= v * x3
                for i in range(nv):
                    Gi = Gt[i]
                    s0, s1, s2, s3 = w[t, i, 0], w[t, i, 1], w[t, i, 2], w[t, i, 3]
                    for k in range(i):
                        g = Gi[k]
                        s0 -= g * w[t, k, 0]
                        s1 -= g * w[t, k, 1]
                        s2 -= g * w[t, k, 2]
                        s3 -= g * w[t, k, 3]
                    d = rd[t, i]
                    w[t, i, 0], w[t, i, 1], w[t, i, 2], w[t, i, 3] = s0 * d, s1 * d, s2 * d, s3 * d
            for t in range(T - 1, -1, -1):  # backward: u_t = G_t^{-T} (y_t - [0; Y_{t+1}^T u_{t+1}])
                Gt = G[t, j]
                if t < T - 1:
                    Yn = Y[t + 1, j]
                    for a in range(p):
                        s0 = s1 = s2 = s3 = 0.0
                        for i in range(nv):
                            v = Yn[a, i]
                            s0 += v * w[t + 1, i, 0]
                            s1 += v * w[t + 1, i, 1]
                            s2 += v * w[t + 1, i, 2]
                            s3 += v * w[t + 1, i, 3]
                        w[t, q + a, 0] -= s0
                        w[t, q + a, 1] -= s1
                        w[t, q + a, 2] -= s2
                        w[t, q + a, 3] -= s3
                for i in range(nv - 1, -1, -1):
                    Gi = Gt[i]
                    d = rd[t, i]
                    x0, x1, x2, x3 = w[t, i, 0] * d, w[t, i, 1] * d, w[t, i, 2] * d, w[t, i, 3] * d
                    w[t, i, 0], w[t, i, 1], w[t, i, 2], w[t, i, 3] = x0, x1, x2, x3
                    for k in range(i):
                        g = Gi[k]
                        w[t, k, 0] -= g * x0
                        w[t, k, 1] -= g * x1
                        w[t, k, 2] -= g * x2
                        w[t, k, 3] -= g * x3
            for t in range(T):
                for i in range(nv):
                    pi = pos[i]
                    for c in range(nc):
                        out[t, j, i, c0 + c] = w[t, pi, c]


@_jit
def jvp(vals, ptr, col, cols, x, r0, out, j0, j1):  # type: ignore[no-untyped-def]
    """out = rows r0.. of J x: out[t, j, r - r0] = cur_t[r] x_t + prev_t[r] x_{t-1}[cols], x (T, M, nv, K),
    out (T, M, m - r0, K) (the projections need the inequality rows only)."""
    T = vals.shape[0]
    m = ptr.shape[0] - 1
    nv = x.shape[2]
    K = x.shape[3]
    # Plain indexing in the loops: a slice taken per entry costs more than the entry's product.
    for j in range(j0, j1):
        for t in range(T):
            for r in range(r0, m):
                o = r - r0
                for c in range(K):
                    out[t, j, o, c] = 0.0
                for e in range(ptr[r], ptr[r + 1]):
                    v = vals[t, j, e]
                    if v == 0.0:
                        continue
                    a = col[e]
                    if a < nv:
                        for c in range(K):
                            out[t, j, o, c] += v * x[t, j, a, c]
                    elif t > 0:
                        ca = cols[a - nv]
                        for c in range(K):
                            out[t, j, o, c] += v * x[t - 1, j, ca, c]


@_jit
def vjp(vals, ptr, col, cols, wt, r0, out, j0, j1):  # type: ignore[no-untyped-def]
    """out = J^T w (x part) for w on rows r0.. (the others zero): wt (T, M, m - r0, K) -> out
    (T, M, nv, K)."""
    T = vals.shape[0]
    m = ptr.shape[0] - 1
    nv = out.shape[2]
    K = out.shape[3]
    for j in range(j0, j1):
        for t in range(T):
            for i in range(nv):
                for c in range(K):
                    out[t, j, i, c] = 0.0
        for t in range(T):
            for r in range(r0, m):
                o = r - r0
                for e in range(ptr[r], ptr[r + 1]):
                    v = vals[t, j, e]
                    if v == 0.0:
                        continue
                    a = col[e]
                    if a < nv:
                        for c in range(K):
                            out[t, j, a, c] += v * wt[t, j, o, c]
                    elif t > 0:
                        ca = cols[a - nv]
                        for c in range(K):
                            out[t - 1, j, ca, c] += v * wt[t, j, o, c]


@_jit
def gather(joint, ptr, col, vals, j0, j1):  # type: ignore[no-untyped-def]
    """vals = the declared entries of dense [cur | prev] blocks joint (T, M, m, nv + p)."""
    T = joint.shape[0]
    m = ptr.shape[0] - 1
    for j in range(j0, j1):
        for t in range(T):
            v = vals[t, j]
            for r in range(m):
                row = joint[t, j, r]
                for e in range(ptr[r], ptr[r + 1]):
                    v[e] = row[col[e]]


@_jit
def drop_columns(vals, col, cols, free, j0, j1):  # type: ignore[no-untyped-def]
    """Multiply every entry by free (T, M, nv) (1 kept, 0 dropped) of its variable: x_t[a] for
    the cur columns, x_{t-1}[cols[a - nv]] for the coupled ones (knot 0 has none)."""
    T = vals.shape[0]
    nv = free.shape[2]
    nnz = col.shape[0]
    for j in range(j0, j1):
        for t in range(T):
            v = vals[t, j]
            f = free[t, j]
            for e in range(nnz):
                a = col[e]
                if a < nv:
                    v[e] *= f[a]
                elif t > 0:
                    v[e] *= free[t - 1, j, cols[a - nv]]


@_jit
def sq_dists(X, out, b0, b1):  # type: ignore[no-untyped-def]
    """out[b, i, j] = |X[b, i] - X[b, j]|^2 for X (B, N, D), problems [b0, b1) (the Stein kernel's)."""
    N = X.shape[1]
    D = X.shape[2]
    for b in range(b0, b1):
        for i in range(N):
            out[b, i, i] = 0.0
            xi = X[b, i]
            for j in range(i):
                xj = X[b, j]
                s = 0.0
                for d in range(D):
                    e = xi[d] - xj[d]
                    s += e * e
                out[b, i, j] = s
                out[b, j, i] = s


@_jit
def stein_sum(sol, jr, zd, kmat, coef, gamma, cr, ne, Sx, Sz, xi, b0, b1):  # type: ignore[no-untyped-def]
    """The Stein sum of a CSVTO iteration from round one's solves, problems [b0, b1):

        S_i = sum_j k_ji [gamma P_j (-grad_j) + coef (P_j (x_i - xbar) - P_j (x_j - xbar))]

    with P_j c = (sol_j[:, c], -zd_j * jr_j[:, c]) for the column c of sol_j (T, M, nv, N + 1):
    c < N - 1 the column x_c - xbar, N - 1 the gradient's and N the solve of J^T D^{-1} C. The
    columns x_i - xbar sum to zero, so P_j (x_{N-1} - xbar) is minus the sum of the others (one
    solve fewer). jr (T, M, ni, N + 1): the inequality rows of J sol; zd (T, M, ni): Z D^{-1};
    kmat (B, N, N): k_ji; coef (B,): 2 / h; cr (T, M, m): C. Writes S as Sx (T, M, nv) and
    Sz (T, M, ni), and xi = dC^T A^{-1} C (T, M, nv + ni) = (sol[:, N], Z D^{-1} (C_ineq - jr[:, N])),
    particle j of problem b at M index b N + j.
    """
    T = sol.shape[0]
    nv = sol.shape[2]
    ni = jr.shape[2]
    N = kmat.shape[1]
    ny = nv + ni
    acc = np.empty((ny, N))
    for b in range(b0, b1):
        cb = coef[b]
        for t in range(T):
            for y in range(ny):
                for i in range(N):
                    acc[y, i] = 0.0
            for j in range(N):
                jj = b * N + j
                kj = kmat[b, j]
                for y in range(ny):
                    if y < nv:
                        col = sol[t, jj, y]
                        scale = 1.0
                        xi[t, jj, y] = col[N]
                    else:
                        col = jr[t, jj, y - nv]
                        scale = -zd[t, jj, y - nv]
                        xi[t, jj, y] = zd[t, jj, y - nv] * (cr[t, jj, ne + y - nv] - col[N])
                    last = 0.0  # the column of x_{N-1} - xbar
                    for i in range(N - 1):
                        last -= col[i]
                    base = gamma * col[N - 1] - cb * (col[j] if j < N - 1 else last)
                    ay = acc[y]
                    for i in range(N - 1):
                        ay[i] += scale * (kj[i] * (base + cb * col[i]))
                    ay[N - 1] += scale * (kj[N - 1] * (base + cb * last))
            for i in range(N):
                for y in range(nv):
                    Sx[t, b * N + i, y] = acc[y, i]
                for y in range(ni):
                    Sz[t, b * N + i, y] = acc[nv + y, i]


def compile_all() -> float:
    """Compile every kernel for the solver's float64 layout (or load it from numba's cache) on
    a tiny problem; returns the seconds it took. ``make env`` runs it once (``python -m
    avo_core.solver.kernels``), so that no solve waits for the compiler."""
    import time

    t0 = time.perf_counter()
    T, M, m, nv, p = 2, 1, 3, 2, 1
    joint = np.ones((T, M, m, nv + p))
    joint[0, :, :, nv:] = 0.0
    dinv = np.ones((T, M, m))
    ptr = np.arange(0, m * (nv + p) + 1, nv + p, dtype=np.int64)
    col = np.tile(np.arange(nv + p, dtype=np.int64), m)
    vals = np.empty((T, M, col.size))
    gather(joint, ptr, col, vals, 0, M)
    cols = np.array([1], dtype=np.int64)
    drop_columns(vals, col, cols, np.ones((T, M, nv)), 0, M)
    pos = np.array([0, 1], dtype=np.int64)
    G, Y = np.empty((T, M, nv, nv)), np.empty((T, M, p, nv))
    ok = np.ones(M, dtype=np.bool_)
    # The factor's entry order (a row's x_t entries by factor position, then x_{t-1}): 0, 1, prev.
    mid = ptr[:-1] + nv
    fpos = np.tile(np.array([0, 1, nv - p], dtype=np.int64), m)
    factor(vals, dinv, ptr, mid, fpos, nv - p, G, Y, ok, 0, M)
    b = np.ones((T, M, nv, 2))
    out = np.empty_like(b)
    ksolve(G, Y, pos, nv - p, b, out, 0, M)
    ksolve4(G, Y, pos, nv - p, b, out, 0, M)
    b5, out5 = np.ones((T, M, nv, 5)), np.empty((T, M, nv, 5))  # four by four, then one (views)
    ksolve4(G, Y, pos, nv - p, b5[..., :4], out5[..., :4], 0, M)
    ksolve(G, Y, pos, nv - p, b5[..., 4:], out5[..., 4:], 0, M)
    r = np.empty((T, M, m, 2))
    jvp(vals, ptr, col, cols, b, 0, r, 0, M)
    vjp(vals, ptr, col, cols, r, 0, out, 0, M)
    X = np.ones((1, 2, 3))
    kmat = np.empty((1, 2, 2))
    sq_dists(X, kmat, 0, 1)
    sol, jr, zd, cr = np.ones((T, 2, nv, 3)), np.ones((T, 2, 1, 3)), np.ones((T, 2, 1)), np.ones((T, 2, m))
    Sx, Sz, xi = np.empty((T, 2, nv)), np.empty((T, 2, 1)), np.empty((T, 2, nv + 1))
    stein_sum(sol, jr, zd, kmat, np.ones(1), 1.0, cr, m - 1, Sx, Sz, xi, 0, 1)
    if not ok.all():
        raise RuntimeError("the structured solver's kernels failed on their warm-up problem")
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"avo_core.solver.kernels: compiled (or loaded from numba's cache) in {compile_all():.1f} s")
