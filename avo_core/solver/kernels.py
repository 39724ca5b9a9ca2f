"""Compiled (numba) kernels of the structured linear algebra and of the Stein sum of CSVTO's
iteration on that path (``sq_dists``, ``stein_sum``: one problem at a time).

Called by ``avo_core.solver.structured`` and ``csvto`` on the CPU, on numpy views of torch tensors.
Every kernel takes the range it works on (particles [j0, j1), groups of four particles [g0, g1), or
problems [b0, b1)) and releases the GIL, so that ``banded._run_split`` runs slices on separate
threads. The layout is the solver's knot-major one: ``(T, M, ...)`` with M = all particles. Read
``structured`` for the mathematics; the names here follow it:

    vals (T, M, nnz):    the declared nonzeros of the Jacobian [cur | prev] of every knot, row
                         by row (compressed rows): row r's entries are vals[..., ptr[r]:ptr[r+1]]
    ptr (m + 1,), col (nnz,): where each row's entries start, and the column of each entry in
                         [x_t (nv) | x_{t-1}[cols] (p)] (the coupled columns of the previous knot)
    pos (nv,):           a knot's columns in factor order, the p coupled ones last (from q = nv - p)
    mid (m,), fpos (nnz,): a row's x_t entries come first, in factor order (ptr[r] to mid[r]), then
                         its x_{t-1} ones; fpos is each entry's factor position (``Pattern``)
    G (T, Mg, nv, nv, 4): lower Cholesky factors of the Schur complements of K (factor order),
                         particles in groups of four (``LANES``): G[t, g, a, b, l] is particle
                         4 g + l's entry (a, b); Mg = ceil(M / 4), the missing particles of the
                         last group factorise K = I
    Y (T, Mg, p, nv, 4): L[t, t-1]^T restricted to the coupled columns (Y[0] unused), grouped so

The factorisation and the solves with K work on the four particles of a group at once: every
operation is one four-wide vector operation (AVX2), the same for each particle since the
particles share the sparsity pattern. numba leaves LLVM's straight-line (SLP) vectoriser off
(numba issue 8705, a miscompilation) and unrolls short loops before its loop vectoriser sees
them, so the vectors are written out: ``vload``, ``vfma`` and the rest below are llvmlite
intrinsics on ``<4 x double>``. Measured on the turn problem (B = 32, one thread, the captured
arguments of a solve, alternating old and new): the factorisation 1.9x and the four-column
solve 2.1x faster than the one-particle kernels they replaced (issue 19's note has the runs).

Compiled on first use and cached beside the module (numba ``cache=True``).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, models, register_model

# Reassociation lets the compiler vectorise the dot products (their order is then the
# compiler's, fixed for a given build); no assumption about NaN or infinity is made, so a
# non-finite entry still fails the factorisation.
_FAST = {"reassoc", "contract", "nsz", "arcp"}
_jit = nb.njit(cache=True, nogil=True, fastmath=_FAST)

# Particles per group of the factorisation and the solves with K (one AVX2 vector of float64).
LANES = 4


# ------------------------------------------------------------------ four-wide float64 vectors
class _Vec4(types.Type):  # type: ignore[misc]
    """Four float64 lanes in one LLVM vector value (a register)."""

    def __init__(self) -> None:
        super().__init__(name="Vec4")


_vec4 = _Vec4()
_V4 = ir.VectorType(ir.DoubleType(), 4)


@register_model(_Vec4)
class _Vec4Model(models.PrimitiveModel):  # type: ignore[misc]
    def __init__(self, dmm, fe_type):  # type: ignore[no-untyped-def]
        super().__init__(dmm, fe_type, _V4)


def _float64_array(arr):  # type: ignore[no-untyped-def]
    """The typing rule of the vector loads and stores: a float64 array (any other is refused)."""
    return isinstance(arr, types.Array) and arr.dtype == types.float64


def _at(context, builder, aty, arr, i):  # type: ignore[no-untyped-def]
    """Pointer to four float64 from element i of the (contiguous) array arr on."""
    data = context.make_array(aty)(context, builder, arr).data
    return builder.bitcast(builder.gep(data, [i]), _V4.as_pointer())


@intrinsic
def vload(typingctx, arr, i):  # type: ignore[no-untyped-def]
    """arr[i : i + 4] of a contiguous 1-D float64 array, as a vector (no bounds check)."""
    if not (_float64_array(arr) and isinstance(i, types.Integer)):
        return None

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return builder.load(_at(context, builder, sig.args[0], args[0], args[1]), align=8)

    return _vec4(arr, i), codegen


@intrinsic
def vstore(typingctx, arr, i, v):  # type: ignore[no-untyped-def]
    """arr[i : i + 4] = v, for a contiguous 1-D float64 array (no bounds check)."""
    if not (_float64_array(arr) and isinstance(i, types.Integer) and v == _vec4):
        return None

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        builder.store(args[2], _at(context, builder, sig.args[0], args[0], args[1]), align=8)
        return context.get_dummy_value()

    return types.none(arr, i, v), codegen


def _lanes(builder, values):  # type: ignore[no-untyped-def]
    v = ir.Constant(_V4, ir.Undefined)
    for k, x in enumerate(values):
        v = builder.insert_element(v, x, ir.Constant(ir.IntType(32), k))
    return v


@intrinsic
def vsplat(typingctx, x):  # type: ignore[no-untyped-def]
    """(x, x, x, x)."""

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return _lanes(builder, [args[0]] * 4)

    return _vec4(types.float64), codegen


@intrinsic
def vmake(typingctx, a, b, c, d):  # type: ignore[no-untyped-def]
    """(a, b, c, d)."""

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return _lanes(builder, args)

    return _vec4(types.float64, types.float64, types.float64, types.float64), codegen


@intrinsic
def vget(typingctx, v, k):  # type: ignore[no-untyped-def]
    """Lane k of v."""
    if not (v == _vec4 and isinstance(k, types.Integer)):
        return None

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        return builder.extract_element(args[0], builder.trunc(args[1], ir.IntType(32)))

    return types.float64(v, k), codegen


def _binary(op: str):  # type: ignore[no-untyped-def]
    @intrinsic
    def vop(typingctx, a, b):  # type: ignore[no-untyped-def]
        if not (a == _vec4 and b == _vec4):
            return None

        def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
            return getattr(builder, op)(args[0], args[1])

        return _vec4(a, b), codegen

    return vop


vadd, vsub, vmul, vdiv = (_binary(op) for op in ("fadd", "fsub", "fmul", "fdiv"))


def _fma(negate: bool):  # type: ignore[no-untyped-def]
    @intrinsic
    def vf(typingctx, a, b, c):  # type: ignore[no-untyped-def]
        if not (a == _vec4 and b == _vec4 and c == _vec4):
            return None

        def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(_V4, [_V4, _V4, _V4]), "llvm.fma.v4f64"
            )
            x = builder.fneg(args[0]) if negate else args[0]
            return builder.call(fn, [x, args[1], args[2]])

        return _vec4(a, b, c), codegen

    return vf


vfma = _fma(False)  # vfma(a, b, c) = a * b + c, fused
vfnma = _fma(True)  # vfnma(a, b, c) = c - a * b, fused


# ------------------------------------------------------------------ K = I + J^T D^{-1} J
@_jit
def _pivot(s):  # type: ignore[no-untyped-def]
    """sqrt(s) and False, or 1 and True where s is not a positive finite pivot (the particle's
    factorisation has failed; 1 keeps its lane finite, the other lanes are not touched)."""
    if not (s > 0.0) or not np.isfinite(s):
        return 1.0, True
    return math.sqrt(s), False


@_jit
def factor(vals, dinv, ptr, mid, fpos, q, G, Y, VL, ok, g0, g1):  # type: ignore[no-untyped-def]
    """Factorise K = I + J^T D^{-1} J (block tridiagonal over knots) for the groups of four
    particles [g0, g1), into G and Y (module docstring: contiguous, float64); VL (T, Mg, nnz, 4)
    receives the entries of J in the same groups, for the solves' products with J (``ksolve``).

    mid, fpos: the Pattern's (a row's x_t entries first, in factor order, from ptr[r] to mid[r],
    then its x_{t-1} entries). ok[j] is set False where a pivot is not positive; that
    particle's G and Y are then unusable (the caller refactorises it with more regularisation).
    Knot t's rows complete K's block t - 1 (their x_{t-1} x_{t-1} part), so knot t - 1 is
    factorised right after them, while its blocks are in cache.
    """
    T, M, nnz = vals.shape
    m = ptr.shape[0] - 1
    Mg, nv = G.shape[1], G.shape[2]
    p = Y.shape[2]
    Gf, Yf, V = G.reshape(-1), Y.reshape(-1), VL.reshape(-1)
    sG, sY, rG = nv * nv * 4, p * nv * 4, nv * 4  # a knot's block of a group, a row of it
    W = np.empty(m * 4)  # the group's D^{-1} of one knot, lanes innermost
    one, zero = vsplat(1.0), vsplat(0.0)
    for g in range(g0, g1):
        bad0 = bad1 = bad2 = bad3 = False
        for t in range(T + 1):
            if t < T:
                gt, yt, vt = (t * Mg + g) * sG, (t * Mg + g) * sY, (t * Mg + g) * nnz * 4
                for a in range(nv):
                    for b in range(a):
                        vstore(Gf, gt + a * rG + 4 * b, zero)
                    vstore(Gf, gt + a * rG + 4 * a, one)
                for i in range(0, sY, 4):
                    vstore(Yf, yt + i, zero)
                for lane in range(4):
                    j = 4 * g + lane
                    for e in range(nnz):
                        V[vt + 4 * e + lane] = vals[t, j, e] if j < M else 0.0
                    for r in range(m):
                        W[4 * r + lane] = dinv[t, j, r] if j < M else 1.0
                # K's blocks, row by row of J: x_t x_t (cur cur), x_{t-1} x_{t-1} (prev prev, into
                # the previous knot's block) and x_t x_{t-1} (cur prev: the coupling Kp_t^T, kept
                # in Y for now). Entries in factor order, so an entry's pairs with those before it
                # are all lower.
                gp = gt - Mg * sG
                for r in range(m):
                    e0, em = ptr[r], mid[r]
                    w = vload(W, 4 * r)
                    for ea in range(e0, em):
                        va = vmul(w, vload(V, vt + 4 * ea))
                        ra = gt + fpos[ea] * rG
                        for eb in range(e0, ea + 1):
                            o = ra + 4 * fpos[eb]
                            vstore(Gf, o, vfma(va, vload(V, vt + 4 * eb), vload(Gf, o)))
                    if t == 0:
                        continue
                    for ea in range(em, ptr[r + 1]):
                        va = vmul(w, vload(V, vt + 4 * ea))
                        pa = fpos[ea]
                        ry = yt + (pa - q) * rG
                        for eb in range(e0, em):
                            o = ry + 4 * fpos[eb]
                            vstore(Yf, o, vfma(va, vload(V, vt + 4 * eb), vload(Yf, o)))
                        rp = gp + pa * rG
                        for eb in range(em, ea + 1):
                            o = rp + 4 * fpos[eb]
                            vstore(Gf, o, vfma(va, vload(V, vt + 4 * eb), vload(Gf, o)))
            if t == 0:
                continue
            k = t - 1  # K's block k is complete
            gk = (k * Mg + g) * sG
            if k > 0:
                # Y_k^T = G22^{-1} Kp_k^T, G22 = the previous factor's coupled (trailing) block,
                # by forward substitution on whole rows; then K_kk - Y_k Y_k^T.
                gq, yk = gk - Mg * sG, (k * Mg + g) * sY
                for b in range(p):
                    rb, gb = yk + b * rG, gq + (q + b) * rG
                    for c in range(b):
                        x = vload(Gf, gb + 4 * (q + c))
                        rc = yk + c * rG
                        for i in range(nv):
                            vstore(Yf, rb + 4 * i, vfnma(x, vload(Yf, rc + 4 * i), vload(Yf, rb + 4 * i)))
                    inv = vdiv(one, vload(Gf, gb + 4 * (q + b)))
                    for i in range(nv):
                        vstore(Yf, rb + 4 * i, vmul(vload(Yf, rb + 4 * i), inv))
                for a in range(nv):
                    for b in range(a + 1):
                        o = gk + a * rG + 4 * b
                        s, s2 = vload(Gf, o), zero  # two chains: the sums are latency-bound
                        c = 0
                        while c + 1 < p:
                            s = vfnma(vload(Yf, yk + c * rG + 4 * a), vload(Yf, yk + c * rG + 4 * b), s)
                            c += 1
                            s2 = vfnma(vload(Yf, yk + c * rG + 4 * a), vload(Yf, yk + c * rG + 4 * b), s2)
                            c += 1
                        if c < p:
                            s = vfnma(vload(Yf, yk + c * rG + 4 * a), vload(Yf, yk + c * rG + 4 * b), s)
                        vstore(Gf, o, vadd(s, s2))
            # The lower Cholesky factor of block k in place, row by row.
            for i in range(nv):
                ri = gk + i * rG
                for j in range(i + 1):
                    rj = gk + j * rG
                    s, s2 = vload(Gf, ri + 4 * j), zero
                    c = 0
                    while c + 1 < j:
                        s = vfnma(vload(Gf, ri + 4 * c), vload(Gf, rj + 4 * c), s)
                        s2 = vfnma(vload(Gf, ri + 4 * c + 4), vload(Gf, rj + 4 * c + 4), s2)
                        c += 2
                    if c < j:
                        s = vfnma(vload(Gf, ri + 4 * c), vload(Gf, rj + 4 * c), s)
                    s = vadd(s, s2)
                    if j < i:
                        vstore(Gf, ri + 4 * j, vdiv(s, vload(Gf, rj + 4 * j)))
                    else:
                        x0, f0 = _pivot(vget(s, 0))
                        x1, f1 = _pivot(vget(s, 1))
                        x2, f2 = _pivot(vget(s, 2))
                        x3, f3 = _pivot(vget(s, 3))
                        bad0, bad1, bad2, bad3 = bad0 or f0, bad1 or f1, bad2 or f2, bad3 or f3
                        vstore(Gf, ri + 4 * i, vmake(x0, x1, x2, x3))
        for lane, bad in enumerate((bad0, bad1, bad2, bad3)):
            if 4 * g + lane < M:
                ok[4 * g + lane] = not bad


@_jit
def _reciprocal_diagonals(Gf, g, Mg, T, nv, rd):  # type: ignore[no-untyped-def]
    """rd[(t nv + i) 4 + lane] = 1 / G[t, g, i, i, lane]: a multiplication, not a division, in the
    sweeps' chains."""
    one = vsplat(1.0)
    for t in range(T):
        gt = (t * Mg + g) * nv * nv * 4
        for i in range(nv):
            vstore(rd, (t * nv + i) * 4, vdiv(one, vload(Gf, gt + (i * nv + i) * 4)))


@_jit
def _lanes_in(src, j0, M, n, dst):  # type: ignore[no-untyped-def]
    """dst[4 i + lane] = src[j0 + lane, i] for i < n (0 for the particles past M): four particles'
    rows, lanes innermost. src (M, >= n)."""
    for lane in range(4):
        j = j0 + lane
        for i in range(n):
            dst[4 * i + lane] = src[j, i] if j < M else 0.0


@_jit
def ksolve(G, Y, VL, ptr, mid, fpos, pos, q, b, per, out, ru, u, rj, jr, g0, g1):  # type: ignore[no-untyped-def]
    """out = K^{-1} (b + J^T u) and jr = rows rj.. of J out, one column at a time, for the groups
    of four particles [g0, g1).

    out (T, M, nv, K) (original column order); b (T, M / per, nv, K): particle j's right-hand
    sides are b[:, j // per] (per > 1: the same for each run of per particles, not copied out to
    each); u (T, M, m - ru, K): weights of the rows ru..
    (ru = m: none), jr (T, M, m - rj, K) (rj = m: none); J's entries are read from VL (T, Mg, nnz, 4),
    the factorisation's copy in groups. The products with J are done while the group's column is
    in cache, four particles per vector operation.
    """
    T, M, nv, K = out.shape
    m = ptr.shape[0] - 1
    Mg, p, nnz = G.shape[1], Y.shape[2], VL.shape[2]
    Gf, Yf, Vf = G.reshape(-1), Y.reshape(-1), VL.reshape(-1)
    sG, sY, rG, sV = nv * nv * 4, p * nv * 4, nv * 4, nnz * 4
    w = np.zeros(T * nv * 4)  # the column of the group's particles, w[(t nv + i) 4 + lane], factor order
    rd = np.empty(T * nv * 4)
    U = np.empty(max(m - ru, m - rj, 1) * 4)  # a knot's row weights, or its rows of J out
    zero = vsplat(0.0)
    for g in range(g0, g1):
        _reciprocal_diagonals(Gf, g, Mg, T, nv, rd)
        for c in range(K):
            for lane in range(4):
                j = 4 * g + lane
                jb = j // per
                for t in range(T):
                    for i in range(nv):
                        w[(t * nv + pos[i]) * 4 + lane] = b[t, jb, i, c] if j < M else 0.0
            if ru < m:  # + J^T u: row r adds u_r times its entries to their variables
                for t in range(T):
                    _lanes_in(u[t, :, :, c], 4 * g, M, m - ru, U)
                    vt, wt, wp = (t * Mg + g) * sV, t * rG, (t - 1) * rG
                    for r in range(ru, m):
                        x = vload(U, 4 * (r - ru))
                        for e in range(ptr[r], mid[r]):
                            o = wt + 4 * fpos[e]
                            vstore(w, o, vfma(vload(Vf, vt + 4 * e), x, vload(w, o)))
                        if t > 0:
                            for e in range(mid[r], ptr[r + 1]):
                                o = wp + 4 * fpos[e]
                                vstore(w, o, vfma(vload(Vf, vt + 4 * e), x, vload(w, o)))
            for t in range(T):  # forward: y_t = G_t^{-1} (b_t - Y_t y_{t-1}[q:])
                gt, wt = (t * Mg + g) * sG, t * rG
                if t > 0:
                    yt, wp = (t * Mg + g) * sY, (t - 1) * rG
                    for a in range(p):
                        x = vload(w, wp + (q + a) * 4)
                        ya = yt + a * rG
                        for i in range(nv):
                            vstore(w, wt + 4 * i, vfnma(vload(Yf, ya + 4 * i), x, vload(w, wt + 4 * i)))
                for i in range(nv):
                    ri = gt + i * rG
                    s, s2 = vload(w, wt + 4 * i), zero
                    k = 0
                    while k + 1 < i:
                        s = vfnma(vload(Gf, ri + 4 * k), vload(w, wt + 4 * k), s)
                        s2 = vfnma(vload(Gf, ri + 4 * k + 4), vload(w, wt + 4 * k + 4), s2)
                        k += 2
                    if k < i:
                        s = vfnma(vload(Gf, ri + 4 * k), vload(w, wt + 4 * k), s)
                    vstore(w, wt + 4 * i, vmul(vadd(s, s2), vload(rd, (t * nv + i) * 4)))
            for t in range(T - 1, -1, -1):  # backward: u_t = G_t^{-T} (y_t - [0; Y_{t+1}^T u_{t+1}])
                gt, wt = (t * Mg + g) * sG, t * rG
                if t < T - 1:
                    yn, wn = ((t + 1) * Mg + g) * sY, (t + 1) * rG
                    for a in range(p):
                        ya = yn + a * rG
                        s, s2 = zero, zero
                        i = 0
                        while i + 1 < nv:
                            s = vfma(vload(Yf, ya + 4 * i), vload(w, wn + 4 * i), s)
                            s2 = vfma(vload(Yf, ya + 4 * i + 4), vload(w, wn + 4 * i + 4), s2)
                            i += 2
                        if i < nv:
                            s = vfma(vload(Yf, ya + 4 * i), vload(w, wn + 4 * i), s)
                        o = wt + (q + a) * 4
                        vstore(w, o, vsub(vload(w, o), vadd(s, s2)))
                for i in range(nv - 1, -1, -1):
                    x = vmul(vload(w, wt + 4 * i), vload(rd, (t * nv + i) * 4))
                    vstore(w, wt + 4 * i, x)
                    ri = gt + i * rG
                    for k in range(i):
                        vstore(w, wt + 4 * k, vfnma(vload(Gf, ri + 4 * k), x, vload(w, wt + 4 * k)))
            for lane in range(4):
                j = 4 * g + lane
                if j < M:
                    for t in range(T):
                        for i in range(nv):
                            out[t, j, i, c] = w[(t * nv + pos[i]) * 4 + lane]
            if rj < m:  # jr = J out: row r's entries times their variables
                for t in range(T):
                    vt, wt, wp = (t * Mg + g) * sV, t * rG, (t - 1) * rG
                    for r in range(rj, m):
                        s = zero
                        for e in range(ptr[r], mid[r]):
                            s = vfma(vload(Vf, vt + 4 * e), vload(w, wt + 4 * fpos[e]), s)
                        if t > 0:
                            for e in range(mid[r], ptr[r + 1]):
                                s = vfma(vload(Vf, vt + 4 * e), vload(w, wp + 4 * fpos[e]), s)
                        vstore(U, 4 * (r - rj), s)
                    for lane in range(4):
                        j = 4 * g + lane
                        if j < M:
                            for r in range(rj, m):
                                jr[t, j, r - rj, c] = U[4 * (r - rj) + lane]


@_jit
def ksolve4(G, Y, VL, ptr, mid, fpos, pos, q, b, per, out, rj, jr, g0, g1):  # type: ignore[no-untyped-def]
    """``ksolve`` four right-hand sides at a time (the last group padded with zeros), without
    the J^T u part: each load of G, Y or VL serves four columns (of four particles each)."""
    T, M, nv, K = out.shape
    m = ptr.shape[0] - 1
    Mg, p, nnz = G.shape[1], Y.shape[2], VL.shape[2]
    Gf, Yf, Vf = G.reshape(-1), Y.reshape(-1), VL.reshape(-1)
    sG, sY, rG, sV = nv * nv * 4, p * nv * 4, nv * 4, nnz * 4
    rW = nv * 16  # a knot of w: four columns of four lanes per row
    w = np.zeros(T * rW)  # w[((t nv + i) 4 + column) 4 + lane], factor order
    rd = np.empty(T * nv * 4)
    U = np.empty(max(m - rj, 1) * 16)  # a knot's rows of J out, four columns
    zero = vsplat(0.0)
    for g in range(g0, g1):
        _reciprocal_diagonals(Gf, g, Mg, T, nv, rd)
        for c0 in range(0, K, 4):
            nc = min(4, K - c0)
            for lane in range(4):
                j = 4 * g + lane
                jb = j // per
                for t in range(T):
                    for i in range(nv):
                        o = (t * nv + pos[i]) * 16 + lane
                        for c in range(4):
                            w[o + 4 * c] = b[t, jb, i, c0 + c] if j < M and c < nc else 0.0
            for t in range(T):  # forward
                gt, wt = (t * Mg + g) * sG, t * rW
                if t > 0:
                    yt, wp = (t * Mg + g) * sY, (t - 1) * rW
                    for a in range(p):
                        o = wp + (q + a) * 16
                        x0, x1, x2, x3 = vload(w, o), vload(w, o + 4), vload(w, o + 8), vload(w, o + 12)
                        ya = yt + a * rG
                        for i in range(nv):
                            y = vload(Yf, ya + 4 * i)
                            o = wt + i * 16
                            vstore(w, o, vfnma(y, x0, vload(w, o)))
                            vstore(w, o + 4, vfnma(y, x1, vload(w, o + 4)))
                            vstore(w, o + 8, vfnma(y, x2, vload(w, o + 8)))
                            vstore(w, o + 12, vfnma(y, x3, vload(w, o + 12)))
                for i in range(nv):
                    oi, ri = wt + i * 16, gt + i * rG
                    s0, s1, s2, s3 = vload(w, oi), vload(w, oi + 4), vload(w, oi + 8), vload(w, oi + 12)
                    for k in range(i):
                        x = vload(Gf, ri + 4 * k)
                        o = wt + k * 16
                        s0 = vfnma(x, vload(w, o), s0)
                        s1 = vfnma(x, vload(w, o + 4), s1)
                        s2 = vfnma(x, vload(w, o + 8), s2)
                        s3 = vfnma(x, vload(w, o + 12), s3)
                    d = vload(rd, (t * nv + i) * 4)
                    vstore(w, oi, vmul(s0, d))
                    vstore(w, oi + 4, vmul(s1, d))
                    vstore(w, oi + 8, vmul(s2, d))
                    vstore(w, oi + 12, vmul(s3, d))
            for t in range(T - 1, -1, -1):  # backward
                gt, wt = (t * Mg + g) * sG, t * rW
                if t < T - 1:
                    yn, wn = ((t + 1) * Mg + g) * sY, (t + 1) * rW
                    for a in range(p):
                        ya = yn + a * rG
                        s0, s1, s2, s3 = zero, zero, zero, zero
                        for i in range(nv):
                            y = vload(Yf, ya + 4 * i)
                            o = wn + i * 16
                            s0 = vfma(y, vload(w, o), s0)
                            s1 = vfma(y, vload(w, o + 4), s1)
                            s2 = vfma(y, vload(w, o + 8), s2)
                            s3 = vfma(y, vload(w, o + 12), s3)
                        o = wt + (q + a) * 16
                        vstore(w, o, vsub(vload(w, o), s0))
                        vstore(w, o + 4, vsub(vload(w, o + 4), s1))
                        vstore(w, o + 8, vsub(vload(w, o + 8), s2))
                        vstore(w, o + 12, vsub(vload(w, o + 12), s3))
                for i in range(nv - 1, -1, -1):
                    oi, ri = wt + i * 16, gt + i * rG
                    d = vload(rd, (t * nv + i) * 4)
                    x0, x1 = vmul(vload(w, oi), d), vmul(vload(w, oi + 4), d)
                    x2, x3 = vmul(vload(w, oi + 8), d), vmul(vload(w, oi + 12), d)
                    vstore(w, oi, x0)
                    vstore(w, oi + 4, x1)
                    vstore(w, oi + 8, x2)
                    vstore(w, oi + 12, x3)
                    for k in range(i):
                        x = vload(Gf, ri + 4 * k)
                        o = wt + k * 16
                        vstore(w, o, vfnma(x, x0, vload(w, o)))
                        vstore(w, o + 4, vfnma(x, x1, vload(w, o + 4)))
                        vstore(w, o + 8, vfnma(x, x2, vload(w, o + 8)))
                        vstore(w, o + 12, vfnma(x, x3, vload(w, o + 12)))
            for lane in range(4):
                j = 4 * g + lane
                if j < M:
                    for t in range(T):
                        for i in range(nv):
                            o = (t * nv + pos[i]) * 16 + lane
                            for c in range(nc):
                                out[t, j, i, c0 + c] = w[o + 4 * c]
            if rj < m:  # jr = J out, as in ksolve
                for t in range(T):
                    vt, wt, wp = (t * Mg + g) * sV, t * rW, (t - 1) * rW
                    for r in range(rj, m):
                        s0, s1, s2, s3 = zero, zero, zero, zero
                        for e in range(ptr[r], mid[r]):
                            x, o = vload(Vf, vt + 4 * e), wt + 16 * fpos[e]
                            s0 = vfma(x, vload(w, o), s0)
                            s1 = vfma(x, vload(w, o + 4), s1)
                            s2 = vfma(x, vload(w, o + 8), s2)
                            s3 = vfma(x, vload(w, o + 12), s3)
                        if t > 0:
                            for e in range(mid[r], ptr[r + 1]):
                                x, o = vload(Vf, vt + 4 * e), wp + 16 * fpos[e]
                                s0 = vfma(x, vload(w, o), s0)
                                s1 = vfma(x, vload(w, o + 4), s1)
                                s2 = vfma(x, vload(w, o + 8), s2)
                                s3 = vfma(x, vload(w, o + 12), s3)
                        o = 16 * (r - rj)
                        vstore(U, o, s0)
                        vstore(U, o + 4, s1)
                        vstore(U, o + 8, s2)
                        vstore(U, o + 12, s3)
                    for lane in range(4):
                        j = 4 * g + lane
                        if j < M:
                            for r in range(rj, m):
                                for c in range(nc):
                                    jr[t, j, r - rj, c0 + c] = U[16 * (r - rj) + 4 * c + lane]


@_jit
def step(px, jr, zd, dinv, reg, vz, xi, ne, aj, ac, clip, per_knot, N, out, b0, b1):  # type: ignore[no-untyped-def]
    """CSVTO's step from the second round's projection, for the problems [b0, b1), in one pass:

        d = aj (px, pz) + ac xi,   pz = -zd jr + reg D^{-1} vz      (the inequality rows' D^{-1})

    clipped to norm <= clip per knot (per_knot) or per particle, into out (B, N, T, nv + ni).
    px (T, M, nv, 1), jr (T, M, ni, 1) (the rows of J px), zd (T, M, ni, 1), dinv (T, M, m),
    reg (M,), vz (T, M, ni, 1), xi (T, M, nv + ni); particle n of problem b at M index b N + n.
    """
    T, _, nv, _ = px.shape
    ni = jr.shape[2]
    for b in range(b0, b1):
        for n in range(N):
            j = b * N + n
            total = 0.0
            for t in range(T):
                o, x = out[b, n, t], xi[t, j]
                s = 0.0
                for y in range(nv):
                    d = aj * px[t, j, y, 0] + ac * x[y]
                    o[y] = d
                    s += d * d
                for y in range(ni):
                    pz = -zd[t, j, y, 0] * jr[t, j, y, 0] + (reg[j] * dinv[t, j, ne + y]) * vz[t, j, y, 0]
                    d = aj * pz + ac * x[nv + y]
                    o[nv + y] = d
                    s += d * d
                if per_knot:
                    scale = min(clip / max(math.sqrt(s), 1e-300), 1.0)
                    for y in range(nv + ni):
                        o[y] *= scale
                total += s
            if not per_knot:
                scale = min(clip / max(math.sqrt(total), 1e-300), 1.0)
                for t in range(T):
                    o = out[b, n, t]
                    for y in range(nv + ni):
                        o[y] *= scale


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
    G, Y = np.empty((T, 1, nv, nv, LANES)), np.empty((T, 1, p, nv, LANES))  # one group
    VL = np.empty((T, 1, col.size, LANES))
    ok = np.ones(M, dtype=np.bool_)
    # The factor's entry order (a row's x_t entries by factor position, then x_{t-1}): 0, 1, prev.
    mid = ptr[:-1] + nv
    fpos = np.tile(np.array([0, 1, nv - p], dtype=np.int64), m)
    factor(vals, dinv, ptr, mid, fpos, nv - p, G, Y, VL, ok, 0, 1)
    fixed = (G, Y, VL, ptr, mid, fpos, pos, nv - p)
    b = np.ones((T, M, nv, 2))
    out = np.empty_like(b)
    none = np.empty((T, M, 0, 2))
    ksolve(*fixed, b, 1, out, m, none, m, none, 0, 1)
    b4, out4, jr4 = np.ones((T, M, nv, 4)), np.empty((T, M, nv, 4)), np.empty((T, M, m - 1, 4))
    ksolve4(*fixed, b4, 1, out4, 1, jr4, 0, 1)
    # The solver's calls: views of wider buffers, four by four and then one, with J^T u and J x.
    b5, out5, jr5 = np.ones((T, M, nv, 5)), np.empty((T, M, nv, 5)), np.empty((T, M, m - 1, 5))
    ksolve4(*fixed, b5[..., :4], 1, out5[..., :4], 1, jr5[..., :4], 0, 1)
    ksolve(*fixed, b5[..., 4:], 1, out5[..., 4:], 0, np.ones((T, M, m, 1)), 1, jr5[..., 4:], 0, 1)
    b1, out1, u1, jr1 = (
        np.ones((T, M, nv, 1)),
        np.empty((T, M, nv, 1)),
        np.ones((T, M, m, 1)),
        np.empty((T, M, m - 1, 1)),
    )
    ksolve(*fixed, b1, 1, out5[..., 4:], 0, u1, 1, jr5[..., 4:], 0, 1)
    ksolve(*fixed, b5[..., 4:], 1, out1, 0, u1, 1, jr1, 0, 1)  # the resampling's projection
    ksolve(*fixed, b1, 1, out1, 0, np.ones((T, M, m, 2))[..., 1:], 1, jr1, 0, 1)
    r = np.empty((T, M, m, 2))
    jvp(vals, ptr, col, cols, b, 0, r, 0, M)
    vjp(vals, ptr, col, cols, r, 0, out, 0, M)
    X = np.ones((1, 2, 3))
    kmat = np.empty((1, 2, 2))
    sq_dists(X, kmat, 0, 1)
    sol, jr, zd, cr = np.ones((T, 2, nv, 3)), np.ones((T, 2, 1, 3)), np.ones((T, 2, 1)), np.ones((T, 2, m))
    Sx, Sz, xi = np.empty((T, 2, nv)), np.empty((T, 2, 1)), np.empty((T, 2, nv + 1))
    stein_sum(sol, jr, zd, kmat, np.ones(1), 1.0, cr, m - 1, Sx, Sz, xi, 0, 1)
    px, jp, zc, vz = (
        np.ones((T, 2, nv, 1)),
        np.ones((T, 2, 1, 1)),
        np.ones((T, 2, 1, 1)),
        np.ones((T, 2, 1, 1)),
    )
    d = np.empty((1, 2, T, nv + 1))
    step(px, jp, zc, np.ones((T, 2, m)), np.ones(2), vz, xi, m - 1, -0.5, 1.0, 10.0, False, 2, d, 0, 1)
    if not ok.all():
        raise RuntimeError("the structured solver's kernels failed on their warm-up problem")
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"avo_core.solver.kernels: compiled (or loaded from numba's cache) in {compile_all():.1f} s")
