"""Structured factorisation of A = dC dC^T + reg I: the column-space system, from the declared sparsity.

Same matrix as ``banded`` (read its docstring for the layout). A knot has more constraint rows
than variables (the turn problem: m = 78 rows, nv = 39 variables), every slack enters one row
only, and a row reads few columns (about 8 of the 54 of [x_t | x_{t-1}[prev_cols]]). With

    J = d C / d x   (block bidiagonal, the x columns only)
    D = diag(0 (equality rows), z^2 (inequality rows)) + reg I     (positive, diagonal)

A = J J^T + D, so all the rows are eliminated at once (the Schur complement of the diagonal
block D in the augmented system): the matrix to factorise is the x-space one

    K = I + J^T D^{-1} J      (T x T blocks of nv x nv, block tridiagonal, K >= I)

with everything the solver needs read from it (push-through identity
J^T (J J^T + D)^{-1} = K^{-1} J^T D^{-1}, Z = diag(z) on the inequality rows):

    projection  P (vx, vz):  px = K^{-1} (vx - J^T Z D^{-1} vz)
                             pz = reg D^{-1} vz - Z D^{-1} J px
    return step dC^T A^{-1} r:  gx = K^{-1} J^T D^{-1} r,   gz = Z D^{-1} (r - J gx)

No step subtracts two large terms (px is K^{-1} applied to the direction itself, not v minus
its row-space part), and Z D^{-1} = z / (z^2 + reg) is bounded. K >= I is positive definite
whatever the rows; only rounding in badly scaled rows can break its factorisation, which
then falls back to more regularisation as the dense path does.

The knot coupling has rank p (the prev_columns): K[t, t-1] = Kp_t E^T with Kp_t = cur_t^T D_t^{-1}
prev_t (nv x p) and E the coupled columns. Each knot's columns are put in an order with the
coupled ones last, so that L[t, t-1] = [0 | Y_t], Y_t = Kp_t G22_{t-1}^{-T} (G22: the trailing
p x p block of the previous factor) and the Schur complement is K_tt - Y_t Y_t^T. Per knot that is
a 39 x 39 Cholesky and a rank-15 update, against the dense path's 78 x 78 Gram product,
Cholesky and 78-row coupling; K's blocks are summed from the declared nonzeros of each row
(``Sparsity``), and the products with J read only those.

On the CPU the factorisation, the solves with K and the products with J are compiled kernels
(``avo_core.solver.kernels``, numba), four particles per vector operation (the solves do the
products with J and J^T of the projections inside, on the column in cache), the groups split over
``solver.linalg_threads``; elsewhere (a GPU) the same K is factorised by ``banded``'s batched
block Cholesky (``kernel="torch"``, also usable on the CPU, for the tests). The result equals the
dense path's up to rounding (the tests hold both to a relative 1e-8 in float64 on every mode
of the real problem, the toys, and batched against single solves).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from avo_core.solver.banded import (
    AnyJacobian,
    BlockCholesky,
    FactorizationError,
    KnotJacobian,
    Workspace,
    _factor_once,
    _run_split,
)
from avo_core.solver.problem import CompactLayout, Sparsity

log = logging.getLogger(__name__)


# From this many right-hand sides on, K^{-1} b takes four columns at a time (``kernels.ksolve4``),
# and the columns beyond a multiple of four one at a time (``kernels.ksolve``): with four lanes of
# particles in each vector, a load of G or Y then serves four columns instead of one.
KSOLVE4_COLUMNS = 4


class SparsityError(ValueError):
    """A problem's Jacobian has an entry its declared sparsity leaves out."""


def check_sparsity(
    sparsity: Sparsity,
    blocks: tuple[Tensor, Tensor, Tensor, Tensor],
    names: tuple[Sequence[str], Sequence[str]],
) -> None:
    """Raise SparsityError naming family, knot and column for the first Jacobian entry outside
    the declared sparsity. blocks: eq_jac_cur, eq_jac_prev, ineq_jac_cur, ineq_jac_prev, each
    (B, N, T, rows, nv); the previous-knot blocks of knot 0 are not read (the start state is data)."""
    ne = blocks[0].shape[-2]
    for blk, mask, rows, wrt in (
        (blocks[0], sparsity.cur[:ne], slice(0, ne), "x_t"),
        (blocks[1], sparsity.prev[:ne], slice(0, ne), "x_{t-1}"),
        (blocks[2], sparsity.cur[ne:], slice(ne, None), "x_t"),
        (blocks[3], sparsity.prev[ne:], slice(ne, None), "x_{t-1}"),
    ):
        if blk.shape[-2] == 0:
            continue
        if wrt == "x_{t-1}":
            blk = blk[:, :, 1:]
        outside = (blk != 0) & ~mask.to(blk.device)
        if bool(outside.any()):
            b, n, t, r, c = outside.nonzero()[0].tolist()
            if wrt == "x_{t-1}":
                t += 1
            row = r + (rows.start or 0)
            raise sparsity_error(names, ne, row, t, wrt == "x_{t-1}", c, b, n)


def sparsity_error(
    names: tuple[Sequence[str], Sequence[str]], ne: int, row: int, t: int, prev: bool, c: int, b: int, n: int
) -> SparsityError:
    """The error for a Jacobian entry outside the declared sparsity: row ``row`` of knot t (the
    equality rows first, ne of them) writes d / d x_{t-1}[c] (prev) or d / d x_t[c]; problem b,
    particle n. names: the equality and the inequality rows' family names."""
    family = names[0][row] if row < ne else names[1][row - ne]
    wrt = "x_{t-1}" if prev else "x_t"
    return SparsityError(
        f"CSVTO: constraint family '{family}' (row {row}) at knot {t} writes d/d {wrt}[{c}] "
        f"(column {c}; problem {b}, particle {n}), which its declared sparsity leaves out: "
        "add the column to the family's declaration (ModeConstraints.sparsity) or fix its Jacobian"
    )


@dataclass(frozen=True)
class Pattern:
    """Where the rows of a knot write in [cur | prev] (``KnotJacobian.joint``), and the factor
    order of a knot's columns; fixed for a solve (the problem's declared sparsity).

    ptr (m + 1,), col (nnz,): row r may write the joint columns col[ptr[r]:ptr[r+1]]; a
        ``CompactJacobian`` holds exactly these entries, in this order (compressed rows). Within
        a row the x_t entries come first, in factor order, then the x_{t-1} ones, ascending
        (mid[r] is the first of those), so that the factorisation's Gram sums need no test of
        which of two entries comes first
    cols (p,):  the columns of x_{t-1} that the prev block holds (its column b is x_{t-1}[cols[b]])
    pos (nv,):  position of each column in the factor order (the coupled columns last, from q)
    flat (nnz,): each entry's index in a knot's flattened dense (m, nv + p) [cur | prev] block
    fpos (nnz,): each entry's position in the factor order of its knot: pos[col] for an x_t
        entry, q + (col - nv) for an x_{t-1} one (of the previous knot's factor)
    """

    ptr: np.ndarray
    col: np.ndarray
    cols: np.ndarray
    pos: np.ndarray
    q: int
    flat: np.ndarray
    mid: np.ndarray
    fpos: np.ndarray

    @property
    def nnz(self) -> int:
        return int(self.col.size)

    @property
    def layout(self) -> CompactLayout:
        """The order of the entries, as a problem's ``evaluate_compact`` is told it."""
        return CompactLayout(ptr=self.ptr, col=self.col, cols=self.cols)

    @property
    def rows(self) -> int:
        return int(self.ptr.size - 1)

    @property
    def nv(self) -> int:
        return int(self.pos.size)

    def entry(self, e: int, nv: int) -> tuple[int, bool, int]:
        """Entry e as (row, of the previous knot, variable of that knot)."""
        r = int(np.searchsorted(self.ptr, e, side="right")) - 1
        a = int(self.col[e])
        return (r, False, a) if a < nv else (r, True, int(self.cols[a - nv]))


def plan_pattern(sparsity: Sparsity | None, prev_cols: Tensor | None, nv: int, m: int) -> Pattern:
    """The Pattern of a problem: from its ``sparsity`` (None: every row may write every column)
    and the coupled columns ``prev_cols`` (None: all nv)."""
    cols = np.arange(nv) if prev_cols is None else prev_cols.cpu().numpy().astype(np.int64)
    p = len(cols)
    if sparsity is None:
        mask = np.ones((m, nv + p), dtype=bool)
    else:
        if tuple(sparsity.cur.shape) != (m, nv):
            raise ValueError(
                f"the problem's declared sparsity is {tuple(sparsity.cur.shape)}, but its Jacobian has "
                f"{m} rows of {nv} variables per knot: declare one entry per row and variable"
            )
        # The prev block holds the coupled columns only; the dense path reads no others either.
        mask = np.concatenate([sparsity.cur.cpu().numpy(), sparsity.prev.cpu().numpy()[:, cols]], axis=1)
    rows, col = np.nonzero(mask)  # row-major: rows ascending, columns ascending within a row
    ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=m), out=ptr[1:])
    coupled = np.zeros(nv, dtype=bool)
    coupled[cols] = True
    order = np.concatenate([np.flatnonzero(~coupled), cols])  # factor position -> column
    pos = np.empty(nv, dtype=np.int64)
    pos[order] = np.arange(nv)
    q = nv - p
    is_prev = col >= nv
    fpos = np.where(is_prev, q + col - nv, pos[np.minimum(col, nv - 1)])
    sort = np.lexsort((fpos, is_prev, rows))  # by row, x_t before x_{t-1}, factor order
    rows, col, fpos, is_prev = rows[sort], col[sort], fpos[sort], is_prev[sort]
    mid = ptr[:-1] + np.bincount(rows[~is_prev], minlength=m)
    flat = (rows * (nv + p) + col).astype(np.int64)
    return Pattern(
        ptr=ptr,
        col=col.astype(np.int64),
        cols=cols,
        pos=pos,
        q=q,
        flat=flat,
        mid=mid.astype(np.int64),
        fpos=fpos.astype(np.int64),
    )


@dataclass
class CompactJacobian:
    """The Jacobian of the slack-augmented constraints as its declared nonzeros only, knot-major:
    what the numba kernels read (``banded.KnotJacobian`` is the dense form).

    values (T, M, nnz): entry e of knot t is d c_t[r] / d [x_t | x_{t-1}[cols]][col[e]] for the
        row r with ptr[r] <= e < ptr[r + 1] (``pattern``); the previous-knot entries of knot 0
        are zero (the start state is data)
    z (T, M, ni): slack variables; ne: equality rows per knot (the first ne); nv: variables per knot
    """

    values: Tensor
    z: Tensor
    ne: int
    nv: int
    pattern: Pattern

    @property
    def horizon(self) -> int:
        return self.values.shape[0]

    @property
    def particles(self) -> int:
        return self.values.shape[1]

    @property
    def rows(self) -> int:
        return self.pattern.rows

    @property
    def prev_cols(self) -> Tensor:
        return torch.from_numpy(self.pattern.cols)

    def select(self, index: Tensor) -> CompactJacobian:
        """The particles ``index`` (M',) of the batch."""
        return CompactJacobian(self.values[:, index], self.z[:, index], self.ne, self.nv, self.pattern)

    def drop_columns(self, free: Tensor, workers: int = 1) -> None:
        """Drop (zero, in place) the entries of the variables free (T, M, nv) marks 0 (1: kept)."""
        vals, pt = _np(self.values), self.pattern
        fn = _np(free.to(self.values.dtype).contiguous())
        _split(
            lambda j0, j1: _kernels().drop_columns(vals, pt.col, pt.cols, fn, j0, j1), self.values, workers
        )


def compact_of(jac: KnotJacobian | CompactJacobian, pattern: Pattern, workers: int = 1) -> CompactJacobian:
    """jac as a CompactJacobian of ``pattern`` (the dense blocks' declared entries, gathered)."""
    if isinstance(jac, CompactJacobian):
        return jac
    joint = _joint(jac)
    T, M = jac.horizon, jac.particles
    vals = joint.new_empty(T, M, pattern.nnz)
    jn, vn, pt = _np(joint), _np(vals), pattern
    _split(lambda j0, j1: _kernels().gather(jn, pt.ptr, pt.col, vn, j0, j1), vals, workers)
    return CompactJacobian(vals, jac.z, jac.ne, jac.cur.shape[-1], pattern)


def _np(t: Tensor) -> np.ndarray:
    return t.detach().numpy()


def _split(kernel: Callable[[int, int], None], like: Tensor, workers: int) -> None:
    """kernel(j0, j1) over the particles (dimension 1 of like), split over ``workers`` threads."""
    _run_split(lambda s: kernel(s.start, s.stop), like.shape[1], workers)


@dataclass
class StructuredFactor:
    """K = I + J^T D^{-1} J factorised (module docstring), with what the projections need.

    dinv (T, M, m): D^{-1};  reg (M,): the regularisation each particle was factorised with.
    Numba kernels: G (T, Mg, nv, nv, 4) and Y (T, Mg, p, nv, 4), float64, the particles in groups
    of four, and VL (T, Mg, nnz, 4), the entries of J so grouped (``kernels``); torch: ``chol``,
    the block Cholesky of K (``banded.BlockCholesky``, dense coupling blocks).
    """

    jac: KnotJacobian | CompactJacobian
    pattern: Pattern
    dinv: Tensor
    reg: Tensor
    workers: int = 1
    G: Tensor | None = None
    Y: Tensor | None = None
    VL: Tensor | None = None
    chol: BlockCholesky | None = None
    _zd: Tensor | None = None

    @property
    def _ne(self) -> int:
        return self.jac.ne

    def zd(self) -> Tensor:
        """Z D^{-1} on the inequality rows, (T, M, ni, 1) (computed once: the factor is final)."""
        if self._zd is None:
            self._zd = (self.jac.z * self.dinv[..., self._ne :]).unsqueeze(-1)
        return self._zd

    def ksolve(self, b: Tensor) -> Tensor:
        """K^{-1} b for b (T, M, nv, K)."""
        if self.chol is not None:
            return self.chol.solve(b.contiguous())
        # The compiled factor is float64 whatever the Jacobian's dtype (its vectors are).
        b64 = b.to(torch.float64)
        out = torch.empty(b.shape, dtype=torch.float64)
        self._ksolve(b64, out)
        return out if b.dtype == torch.float64 else out.to(b.dtype)

    def _ksolve(
        self,
        b: Tensor,
        out: Tensor,
        u: Tensor | None = None,
        first_u: int = 0,
        jr: Tensor | None = None,
        first_jr: int = 0,
        per: int = 1,
    ) -> None:
        """The compiled kernels: out = K^{-1} (b + J^T u) and, given jr, jr = rows first_jr.. of
        J out; out (T, M, nv, K), b (T, M / per, nv, K) (particle j's columns are b[:, j // per]),
        u (T, M, m - first_u, K) on rows first_u.. (None: 0), jr (T, M, m - first_jr, K), all
        float64 (views of wider buffers are fine).

        The products with J are done by the solve kernels on the group's column while it is in
        cache (J's entries: VL), not by separate passes. Four columns at a time from
        ``KSOLVE4_COLUMNS`` on (without u), the rest one by one.
        """
        assert self.G is not None and self.Y is not None and self.VL is not None
        T, M, _, K = out.shape
        m = self.jac.rows
        none = np.empty((T, M, 0, K))
        ru, un = (m, none) if u is None else (first_u, _np(u))
        rj, jn = (m, none) if jr is None else (first_jr, _np(jr))
        K4 = K - K % 4 if K >= KSOLVE4_COLUMNS and u is None else 0  # by fours, the rest one by one
        pt, kern, bn, on = self.pattern, _kernels(), _np(b), _np(out)
        fixed = (_np(self.G), _np(self.Y), _np(self.VL), pt.ptr, pt.mid, pt.fpos, pt.pos, pt.q)

        def part(sl: slice) -> None:
            if K4:
                kern.ksolve4(*fixed, bn[..., :K4], per, on[..., :K4], rj, jn[..., :K4], sl.start, sl.stop)
            if K4 < K:
                r = slice(K4, None)
                kern.ksolve(
                    *fixed, bn[..., r], per, on[..., r], ru, un[..., r], rj, jn[..., r], sl.start, sl.stop
                )

        _run_split(part, self.G.shape[1], self.workers)

    def _jvp(self, x: Tensor, first: int = 0) -> Tensor:
        """Rows first.. of J x (the x columns only), x (T, M, nv, K) -> (T, M, m - first, K)."""
        if isinstance(self.jac, KnotJacobian):
            return self.jac.jvp(x)[:, :, first:]
        return self._product("jvp", x.contiguous(), self.jac.rows - first, first)

    def _vjp(self, w: Tensor, first: int = 0) -> Tensor:
        """J^T w (the x columns only) for w (T, M, m - first, K) on rows first.. (the others
        zero) -> (T, M, nv, K)."""
        if isinstance(self.jac, KnotJacobian):
            if first:
                T, M, _, K = w.shape
                full = w.new_zeros(T, M, self.jac.rows, K)
                full[:, :, first:] = w
                w = full
            return self.jac.vjp(w)[0]
        return self._product("vjp", w.contiguous(), self.jac.nv, first)

    def _product(self, kernel: str, v: Tensor, rows: int, first: int) -> Tensor:
        """The kernel ``jvp`` or ``vjp`` applied to v (T, M, ., K) from row first, into (T, M, rows, K)."""
        assert isinstance(self.jac, CompactJacobian)
        vals, pt = _np(self.jac.values), self.pattern
        out = v.new_empty(v.shape[0], v.shape[1], rows, v.shape[-1])
        fn = getattr(_kernels(), kernel)
        _split(
            lambda j0, j1: fn(vals, pt.ptr, pt.col, pt.cols, _np(v), first, _np(out), j0, j1), v, self.workers
        )
        return out

    def project(self, jac: AnyJacobian, vx: Tensor, vz: Tensor | None) -> tuple[Tensor, Tensor]:
        """P v = v - dC^T A^{-1} dC v for v = (vx (T, M, nv, K), vz (T, M, ni, K) or None = 0)."""
        zd = self.zd()
        if self.compiled:  # one kernel: the product with J^T, the solve and the product with J
            T, M, nv, K = vx.shape
            px = torch.empty(T, M, nv, K, dtype=torch.float64)
            jr = torch.empty(T, M, zd.shape[2], K, dtype=torch.float64)
            u = None if vz is None else (zd * vz).neg_().to(torch.float64)
            self._ksolve(vx.to(torch.float64), px, u, self._ne, jr, self._ne)
            px, jr = px.to(vx.dtype), jr.to(vx.dtype)
        else:
            bx = vx if vz is None else vx - self._vjp(zd * vz, self._ne)
            px = self.ksolve(bx)
            jr = self._jvp(px, self._ne)
        pz = -zd * jr
        if vz is not None:
            pz += (self.reg[None, :, None, None] * self.dinv[..., self._ne :, None]) * vz
        return px, pz

    def step(
        self,
        vx: Tensor,
        vz: Tensor,
        xi: Tensor,
        coef: float,
        alpha_c: float,
        clip: float,
        per_knot: bool,
        problems: int,
    ) -> Tensor:
        """CSVTO's step on the compiled path: d = coef P v + alpha_c xi for v = (vx, vz)
        (T, M, nv | ni, 1), xi (T, M, nv + ni), clipped to norm <= clip per knot (per_knot) or per
        particle; returns d as (B, N, T, nv + ni), B = problems. P v is ``project``'s, by the
        compiled solve, and the rest is one pass of ``kernels.step`` (no tensor operations)."""
        assert self.compiled
        zd, f64, ne = self.zd(), torch.float64, self._ne
        T, M, nv, _ = vx.shape
        ni = zd.shape[2]
        px = torch.empty(T, M, nv, 1, dtype=f64)
        jr = torch.empty(T, M, ni, 1, dtype=f64)
        self._ksolve(vx.to(f64), px, (zd * vz).neg_().to(f64), ne, jr, ne)
        N = M // problems
        out = torch.empty(problems, N, T, nv + ni, dtype=f64)
        arrays = [_np(t.to(f64).contiguous()) for t in (px, jr, zd, self.dinv, self.reg, vz, xi)]
        on = _np(out)

        def part(sl: slice) -> None:
            _kernels().step(*arrays, ne, coef, alpha_c, clip, per_knot, N, on, sl.start, sl.stop)

        _run_split(part, problems, self.workers)
        return out

    def project_solve(self, jac: AnyJacobian, vx: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """P (vx, 0) and dC^T A^{-1} r, with one solve with K: (px, pz, gx, gz)."""
        K = vx.shape[-1]
        zd = self.zd()
        sol = self.ksolve(torch.cat([vx, self._vjp(self.dinv.unsqueeze(-1) * r)], dim=-1))
        jr = self._jvp(sol, self._ne)
        px, gx = sol[..., :K], sol[..., K:]
        pz = -zd * jr[..., :K]
        gz = zd * (r[:, :, self._ne :] - jr[..., K:])
        return px, pz, gx, gz

    @property
    def compiled(self) -> bool:
        """Factorised by the numba kernels (G, Y), not by banded's block Cholesky."""
        return self.G is not None

    def solve_shared(self, shared: Tensor, vx: Tensor, r: Tensor, ws: Workspace) -> tuple[Tensor, Tensor]:
        """``project_solve``'s one solve with K for the columns [shared | vx | J^T D^{-1} r], where
        shared (T, B, nv, S) is the same for the M / B particles of each problem (CSVTO's
        x_i - xbar): the compiled kernels read it where it is (the torch factor: copied once per
        particle, into the solve's own right-hand sides).

        vx (T, M, nv, K), r (T, M, m, 1) -> sol = K^{-1} [...] (T, M, nv, S + K + 1) and jr, the
        inequality rows of J sol (T, M, ni, S + K + 1); the compiled path returns them in ws's
        buffers (valid until its next call). Column by column, P (v, 0) =
        (sol, -Z D^{-1} jr) for the first S + K, and dC^T A^{-1} r = (sol, Z D^{-1} (r_ineq - jr))
        for the last.
        """
        T, B, nv, ns = shared.shape
        M, K = vx.shape[1], vx.shape[-1]
        if not self.compiled:
            rhs = ws.get("shared_rhs", (T, M, nv, ns + K + 1), vx)
            rhs.view(T, B, M // B, nv, -1)[..., :ns] = shared.unsqueeze(2)
            rhs[..., ns : ns + K] = vx
            rhs[..., ns + K :] = self._vjp(self.dinv.unsqueeze(-1) * r)
            sol = self.ksolve(rhs)
            return sol, self._jvp(sol, self._ne)
        # The compiled kernels, into the workspace's buffers: the shared columns read once per
        # problem (per = M / B), vx, and J^T D^{-1} r with its product with J^T inside the
        # solve; the products with J inside all three.
        f64, ne = torch.float64, self._ne
        n, ni = ns + K, self.zd().shape[2]
        sol = ws.get("shared_sol", (T, M, nv, n + 1), vx, dtype=f64)
        jr = ws.get("shared_jr", (T, M, ni, n + 1), vx, dtype=f64)
        self._ksolve(shared.to(f64), sol[..., :ns], jr=jr[..., :ns], first_jr=ne, per=M // B)
        self._ksolve(vx.to(f64), sol[..., ns:n], jr=jr[..., ns:n], first_jr=ne)
        zero = vx.new_zeros(T, 1, nv, 1, dtype=f64)  # one zero column for every particle (per = M)
        u = (self.dinv.unsqueeze(-1) * r).to(f64)
        self._ksolve(zero, sol[..., n:], u, 0, jr[..., n:], ne, per=M)
        return sol, jr

    def solve(self, r: Tensor) -> Tensor:
        """A^{-1} r for r (T, M, m, K) (diagnostics and tests: the solver never needs it)."""
        s = self.ksolve(self._vjp(self.dinv.unsqueeze(-1) * r))
        return self.dinv.unsqueeze(-1) * (r - self._jvp(s))


_KERNELS = None


def _kernels():  # type: ignore[no-untyped-def]
    """The compiled kernels, imported (and, the first time on a machine, compiled) on first use."""
    global _KERNELS
    if _KERNELS is None:
        from avo_core.solver import kernels

        _KERNELS = kernels
    return _KERNELS


def _joint(jac: KnotJacobian) -> Tensor:
    """[cur | prev] of jac as one contiguous (T, M, m, nv + p) tensor, prev[0] = 0."""
    if jac.joint is not None and jac.joint.is_contiguous():
        return jac.joint
    joint = torch.cat([jac.cur, jac.prev], dim=-1)
    joint[0, ..., jac.cur.shape[-1] :] = 0.0
    jac.joint = joint
    return joint


def _dinv(jac: KnotJacobian | CompactJacobian, regs: Tensor) -> Tensor:
    """D^{-1} (T, M, m): 1 / reg on the equality rows, 1 / (z^2 + reg) on the inequality rows."""
    T, M, m = jac.horizon, jac.particles, jac.rows
    d = regs[None, :, None].expand(T, M, m).clone()
    d[..., jac.ne :] += jac.z.square()
    return d.reciprocal_()


def _factor_numba(
    jac: CompactJacobian,
    dinv: Tensor,
    G: Tensor,
    Y: Tensor,
    VL: Tensor,
    workers: int,
    index: Sequence[int] | None = None,
) -> Tensor:
    """Factorise K into G, Y and VL (J's entries), all float64, the particles in groups of
    ``kernels.LANES``: every group (index None, split over workers), or the groups that hold the
    particles ``index`` (their other particles come out as before: same inputs, same
    operations); returns ok (M,) bool."""
    ok = torch.ones(jac.particles, dtype=torch.bool)
    f64 = torch.float64
    vn, dn = _np(jac.values.to(f64).contiguous()), _np(dinv.to(f64).contiguous())
    Gn, Yn, Vn, okn, pt = _np(G), _np(Y), _np(VL), _np(ok), jac.pattern

    def part(sl: slice) -> None:
        _kernels().factor(vn, dn, pt.ptr, pt.mid, pt.fpos, pt.q, Gn, Yn, Vn, okn, sl.start, sl.stop)

    if index is None:
        _run_split(part, G.shape[1], workers)
    else:
        lanes = _kernels().LANES
        for g in sorted({j // lanes for j in index}):
            part(slice(g, g + 1))
    return ok


def _factor_torch(jac: KnotJacobian, dinv: Tensor, workers: int) -> tuple[BlockCholesky, Tensor]:
    """K factorised by banded's block Cholesky, its coupling blocks K[t, t-1] = Kp_t E^T dense:
    the kernels' product Y_t Y_t^T of the Schur update, not the low-rank Kp (V^T V) Kp^T, which
    lost five digits more to rounding here (K's condition grows as 1 / reg)."""
    joint = _joint(jac)
    T, M, nv = jac.horizon, jac.cur.shape[1], jac.cur.shape[-1]
    cols = torch.arange(nv, device=joint.device) if jac.prev_cols is None else jac.prev_cols
    gram = joint.transpose(-1, -2) @ (joint * dinv.unsqueeze(-1))  # (T, M, nv + p, nv + p)
    diag = gram[..., :nv, :nv].clone()
    diag.diagonal(dim1=-2, dim2=-1).add_(1.0)
    sub = joint.new_zeros(max(T - 1, 0), M, nv, nv)
    if T > 1:
        diag[:-1, :, cols.unsqueeze(-1), cols] += gram[1:, :, nv:, nv:]
        sub[..., cols] = gram[1:, :, :nv, nv:]
    G, WT, ok = _factor_once(diag, sub, None, workers)
    return BlockCholesky(G=G, WT=WT, reg=dinv.new_zeros(M), workers=workers), ok


def factor_structured(
    jac: KnotJacobian | CompactJacobian,
    pattern: Pattern,
    reg: float,
    fallback_factor: float = 100.0,
    max_tries: int = 6,
    workers: int = 1,
    ws: Workspace | None = None,
    kernel: str = "auto",
) -> StructuredFactor:
    """Factorise K = I + J^T D^{-1} J of jac (module docstring).

    kernel: "numba" (the compiled kernels, CPU only), "torch" (batched tensor operations, any
    device) or "auto" (numba on the CPU, torch elsewhere). The numba kernels read the compact
    form (a dense jac is gathered into it); the torch ones the dense blocks.

    Where a factorisation fails (rounding only: K >= I), that particle is refactorised with the
    regularisation multiplied by ``fallback_factor``, up to ``max_tries`` times; each fallback is
    logged. Raises FactorizationError when that is not enough.
    """
    like = jac.values if isinstance(jac, CompactJacobian) else jac.cur
    dev = like.device
    use = ("numba" if dev.type == "cpu" else "torch") if kernel == "auto" else kernel
    if use not in ("numba", "torch"):
        raise ValueError(f"kernel must be 'auto', 'numba' or 'torch', got {kernel!r}")
    if use == "numba" and dev.type != "cpu":
        raise ValueError(f"the numba kernels run on the CPU only; the Jacobian is on {dev}")
    if use == "torch" and isinstance(jac, CompactJacobian):
        raise ValueError(
            "the torch kernel reads the dense Jacobian blocks (KnotJacobian), not the compact form"
        )
    M = jac.particles
    regs = torch.full((M,), float(reg), dtype=like.dtype, device=dev)
    if use == "torch":
        assert isinstance(jac, KnotJacobian)
        dinv = _dinv(jac, regs)
        chol, ok = _factor_torch(jac, dinv, workers)
        fac = StructuredFactor(jac, pattern, dinv, regs, workers, chol=chol)
    else:
        jac = compact_of(jac, pattern, workers)
        dinv = _dinv(jac, regs)
        T, nv, p = jac.horizon, jac.nv, len(pattern.cols)
        wsp = ws if ws is not None else Workspace()
        lanes = _kernels().LANES
        groups = -(-M // lanes)
        G = wsp.get("kfactor", (T, groups, nv, nv, lanes), like, dtype=torch.float64)
        Y = wsp.get("kcoupling", (T, groups, p, nv, lanes), like, dtype=torch.float64)
        VL = wsp.get("kvalues", (T, groups, pattern.nnz, lanes), like, dtype=torch.float64)
        ok = _factor_numba(jac, dinv, G, Y, VL, workers)
        fac = StructuredFactor(jac, pattern, dinv, regs, workers, G=G, Y=Y, VL=VL)
    tries = 0
    while not bool(ok.all()):
        bad = (~ok).nonzero().squeeze(-1)
        if tries >= max_tries:
            raise FactorizationError(
                f"CSVTO: I + dC^T D^-1 dC could not be factorised for particle {int(bad[0])} even with "
                f"regularisation {float(regs[bad[0]]):.3g}; the constraint Jacobian is probably "
                "badly scaled (rows many orders of magnitude apart) or not finite: rescale the constraints"
            )
        tries += 1
        regs[bad] *= fallback_factor
        dinv[:, bad] = _dinv(jac.select(bad), regs[bad])
        if isinstance(jac, KnotJacobian):
            chol, ok = _factor_torch(jac, dinv, workers)
            fac.chol = chol
        else:
            assert fac.G is not None and fac.Y is not None and fac.VL is not None
            ok[bad] = _factor_numba(jac, dinv, fac.G, fac.Y, fac.VL, workers, bad.tolist())[bad]
        log.warning(
            "CSVTO: factorisation of I + dC^T D^-1 dC failed for %d particle(s); retried with "
            "regularisation x%g (try %d of %d)",
            int(bad.numel()),
            fallback_factor,
            tries,
            max_tries,
        )
    fac.reg = regs
    fac._zd = None  # D changed with the regularisation of any fallback
    return fac
