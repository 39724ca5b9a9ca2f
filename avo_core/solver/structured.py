"""Structured factorisation of A = dC dC^T + reg I from the problem's declared sparsity.

Same matrix as ``banded`` (read its docstring for the layout), solved in two stages:

1. Elimination of a diagonal block. Rows that touch exactly one column of their own knot,
   x_t[c], and one of the previous knot, x_{t-1}[p] (the joint limits on q_{t-1} + dq_{t-1}),
   with c never read by the next knot and no two such rows sharing a column at any knot,
   have a diagonal block A_LL = diag(d), d = a^2 + b^2 + z^2 + reg (a, b their two
   Jacobian entries). They are eliminated first: the Schur complement

       S = A_RR - A_RL A_LL^{-1} A_LR = J_R (I - J_L^T A_LL^{-1} J_L) J_R^T + D_R

   has I - J_L^T A_LL^{-1} J_L = F F^T block diagonal with one 2 x 2 block per eliminated row
   (on the column pair x_{t-1}[p], x_t[c]), so S = J' J'^T + D_R with J' = J_R F: the same
   block-bidiagonal shape with fewer rows (66 of 78 on the turn problem), factorised by the
   block Cholesky of ``banded``. A solve is then w_R = S^{-1} (r_R - A_RL r_L / d),
   w_L = (r_L - A_LR w_R) / d, with A_RL and A_LR applied through J_R's entries in the
   eliminated columns (no m x m products).
2. The knot recursion on the coupling only. With L[t, t-1] = U_t V_{t-1}^T (rank p, the
   previous-knot columns the rows read), the forward sweep
   y_t = G_t^{-1} (r_t - U_t V_{t-1}^T y_{t-1}) is carried as h_t = V_t^T y_t (p values):
   h_t = V_t^T G_t^{-1} r_t - M_t h_{t-1}, M_t = V_t^T G_t^{-1} U_t, and the backward sweep
   likewise, so each of the T sequential steps is one p x p product; the triangular solves
   with G_t run once for all knots together. Its preparation (G_t^{-1} U_t, G_t^{-T} V_t) costs
   more on the CPU than its fewer operations save (bench/csvto_structured.py), so the solver
   uses it on a GPU only, where the count of kernel launches is the cost.

The result equals the dense path's up to rounding (the tests hold both to a relative 1e-8
in float64 on every mode of the real problem). The eliminated rows keep the configured
regularisation; a fallback (more regularisation after a failed Cholesky) applies to the
rest of the rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from avo_core.solver.banded import (
    BlockCholesky,
    KnotJacobian,
    Workspace,
    _run_split,
    factor_gram,
)
from avo_core.solver.problem import Sparsity


class SparsityError(ValueError):
    """A problem's Jacobian has an entry its declared sparsity leaves out."""


class _Index:
    """Indices along one dimension, applied as slices where they form a few contiguous runs."""

    def __init__(self, idx: list[int], device: torch.device) -> None:
        self.tensor = torch.tensor(idx, dtype=torch.long, device=device)
        runs: list[tuple[int, int]] = []
        for i in idx:
            if runs and runs[-1][0] + runs[-1][1] == i:
                runs[-1] = (runs[-1][0], runs[-1][1] + 1)
            else:
                runs.append((i, 1))
        self.runs = runs if len(runs) <= 3 else None

    def numel(self) -> int:
        return int(self.tensor.numel())

    def take(self, t: Tensor, dim: int) -> Tensor:
        """t's entries at the indices along dim (a new tensor)."""
        if self.runs is None:
            return t.index_select(dim, self.tensor)
        if len(self.runs) == 1:
            return t.narrow(dim, *self.runs[0]).clone()
        return torch.cat([t.narrow(dim, a, n) for a, n in self.runs], dim)

    def take_into(self, dst: Tensor, dim: int, src: Tensor) -> None:
        """dst = src's entries at the indices along dim, written into dst."""
        if self.runs is None:
            dst.copy_(src.index_select(dim, self.tensor))
            return
        off = 0
        for a, n in self.runs:
            dst.narrow(dim, off, n).copy_(src.narrow(dim, a, n))
            off += n

    def put(self, dst: Tensor, dim: int, src: Tensor) -> None:
        """dst[..., idx, ...] = src along dim, in place."""
        if self.runs is None:
            dst.index_copy_(dim, self.tensor, src)
            return
        off = 0
        for a, n in self.runs:
            dst.narrow(dim, a, n).copy_(src.narrow(dim, off, n))
            off += n


@dataclass(frozen=True)
class Elimination:
    """The rows eliminated first (see the module docstring), from a problem's sparsity.

    rows_l (nL,), rows_r (nR,): row numbers (of the m per knot) eliminated / kept, increasing
    cur_col (nL,): c, the column of x_t each eliminated row reads
    prev_col (nL,): p, the column of x_{t-1} it reads; prev_pos: p's place among prev_cols
    z_l (nL,), z_r: their slack numbers (of the ni); ne_r: equality rows kept (all of them)
    """

    rows_l: _Index
    rows_r: _Index
    cur_col: _Index
    prev_col: _Index
    prev_pos: _Index
    z_l: _Index
    z_r: _Index
    ne_r: int


def plan_elimination(
    sparsity: Sparsity, prev_cols: Tensor | None, ne: int, device: torch.device
) -> Elimination | None:
    """The eliminable rows of a problem (None when there are none).

    A row qualifies when it is an inequality, its declared sparsity has one column c of its
    knot and one column p of the previous knot, p is one of the prev_cols and c is not (so
    x_t[c] is read by knot t only), and no row taken before reads c or p.
    """
    if prev_cols is None:
        return None
    prev_list = [int(c) for c in prev_cols.tolist()]
    prev_set = set(prev_list)
    cur_m, prev_m = sparsity.cur.cpu(), sparsity.prev.cpu()
    m = cur_m.shape[0]
    taken_c: set[int] = set()
    taken_p: set[int] = set()
    rows_l: list[int] = []
    cur_col: list[int] = []
    prev_col: list[int] = []
    for r in range(ne, m):
        cs = cur_m[r].nonzero().flatten().tolist()
        ps = prev_m[r].nonzero().flatten().tolist()
        if len(cs) != 1 or len(ps) != 1:
            continue
        c, p = cs[0], ps[0]
        if p not in prev_set or c in prev_set or c in taken_c or p in taken_p:
            continue
        taken_c.add(c)
        taken_p.add(p)
        rows_l.append(r)
        cur_col.append(c)
        prev_col.append(p)
    if not rows_l:
        return None
    rows_r = [r for r in range(m) if r not in set(rows_l)]

    def t(v: list[int]) -> _Index:
        return _Index(v, device)

    return Elimination(
        rows_l=t(rows_l),
        rows_r=t(rows_r),
        cur_col=t(cur_col),
        prev_col=t(prev_col),
        prev_pos=t([prev_list.index(p) for p in prev_col]),
        z_l=t([r - ne for r in rows_l]),
        z_r=t([r - ne for r in rows_r if r >= ne]),
        ne_r=ne,
    )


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
            family = (names[0] if row < ne else names[1])[r]
            raise SparsityError(
                f"CSVTO: constraint family '{family}' (row {row}) at knot {t} writes d/d {wrt}[{c}] "
                f"(column {c}; problem {b}, particle {n}), which its declared sparsity leaves out: "
                "add the column to the family's declaration (ModeConstraints.sparsity) or fix its Jacobian"
            )


@dataclass
class _Recursion:
    """A BlockCholesky with low-rank coupling, prepared for the p-dimensional knot recursion.

    kf (T-1, M, m, p): G_t^{-1} U_t for t >= 1;  kb (T-1, M, m, p): G_t^{-T} V_t for t <= T-2;
    mf (T-2, M, p, p): V_t^T G_t^{-1} U_t for 1 <= t <= T-2.
    """

    chol: BlockCholesky
    kf: Tensor
    kb: Tensor
    mf: Tensor

    @classmethod
    def of(cls, chol: BlockCholesky) -> _Recursion:
        G, V, U = chol.G, chol.WT, chol.U
        assert U is not None
        T = G.shape[0]
        if T == 1:
            e = G.new_zeros(0, *G.shape[1:3], U.shape[-1])
            return cls(chol, e, e, G.new_zeros(0, G.shape[1], U.shape[-1], U.shape[-1]))
        kf = torch.empty(T - 1, *U.shape[1:], dtype=G.dtype, device=G.device)
        kb = torch.empty_like(kf)
        mf = torch.empty(T - 2, G.shape[1], U.shape[-1], U.shape[-1], dtype=G.dtype, device=G.device)

        def part(s: slice) -> None:
            g = G[:, s]
            kf[:, s] = torch.linalg.solve_triangular(g[1:], U[1:, s], upper=False)
            kb[:, s] = torch.linalg.solve_triangular(g[:-1].transpose(-1, -2), V[:, s], upper=True)
            if T > 2:
                mf[:, s] = kb[1:, s].transpose(-1, -2) @ U[1:-1, s]

        _run_split(part, G.shape[1], chol.workers)
        return cls(chol, kf, kb, mf)

    def solve_part(self, s: slice, r: Tensor) -> Tensor:
        """A^{-1} r for the particles s, r (T, |s|, m, K)."""
        G, U = self.chol.G[:, s], self.chol.U
        assert U is not None
        U = U[:, s]
        kf, kb, mf = self.kf[:, s], self.kb[:, s], self.mf[:, s]
        T = G.shape[0]
        y = torch.linalg.solve_triangular(G, r, upper=False)  # G_t^{-1} r_t, all knots at once
        if T > 1:
            h = kb.transpose(-1, -2) @ r[:-1]  # V_t^T G_t^{-1} r_t, t <= T-2, (T-1, M, p, K)
            for t in range(1, T - 1):
                h[t] = torch.baddbmm(h[t], mf[t - 1], h[t - 1], alpha=-1.0)
            y[1:] -= kf @ h
        u = torch.linalg.solve_triangular(G.transpose(-1, -2), y, upper=True)  # G_t^{-T} y_t
        if T > 1:
            g = U[1:].transpose(-1, -2) @ u[1:]  # g_t = U_{t+1}^T (G^{-T} y)_{t+1}, t <= T-2
            for t in range(T - 3, -1, -1):
                g[t] = torch.baddbmm(g[t], mf[t].transpose(-1, -2), g[t + 1], alpha=-1.0)
            u[:-1] -= kb @ g
        return u


@dataclass
class StructuredFactor:
    """The structured factor of A: the eliminated rows' data and the factor of the rest.

    Quacks like ``BlockCholesky`` where the solver needs it: ``solve`` and ``reg``.
    """

    rec: _Recursion | None  # the rest's factor with the knot recursion (low-rank coupling)
    dense: BlockCholesky | None  # or without it (coupling of full rank)
    elim: Elimination | None
    a: Tensor | None = None  # (T, M, nL) the eliminated rows' entries in x_t[c]
    b: Tensor | None = None  # (T, M, nL) in x_{t-1}[p] (0 at knot 0)
    d: Tensor | None = None  # (T, M, nL) their diagonal of A
    jc: Tensor | None = None  # (T, M, nR, nL) the kept rows' entries in x_t[c]
    jpp: Tensor | None = None  # in x_{t-1}[p]
    jcp: Tensor | None = None  # in x_t[p] (read by the eliminated rows of knot t+1)
    workers: int = 1

    @property
    def reg(self) -> Tensor:
        return self.rec.chol.reg if self.rec is not None else self._dense().reg

    def _dense(self) -> BlockCholesky:
        assert self.dense is not None
        return self.dense

    def _solve_rest(self, s: slice, r: Tensor) -> Tensor:
        if self.rec is not None:
            return self.rec.solve_part(s, r)
        d = self._dense()
        return BlockCholesky(d.G[:, s], d.WT[:, s], d.reg[s], None if d.U is None else d.U[:, s]).solve(r)

    def solve(self, r: Tensor) -> Tensor:
        """A^{-1} r for r (T, M, m, K) -> (T, M, m, K)."""
        out = torch.empty_like(r)

        def part(s: slice) -> None:
            rs = r[:, s]
            if self.elim is None:
                out[:, s] = self._solve_rest(s, rs)
                return
            e = self.elim
            assert self.a is not None and self.b is not None and self.d is not None
            assert self.jc is not None and self.jpp is not None and self.jcp is not None
            a, b, d = self.a[:, s, :, None], self.b[:, s, :, None], self.d[:, s, :, None]
            jc, jpp, jcp = self.jc[:, s], self.jpp[:, s], self.jcp[:, s]
            sl = e.rows_l.take(rs, 2) / d  # A_LL^{-1} r_L, (T, M, nL, K)
            bs = b * sl
            rhs = e.rows_r.take(rs, 2)
            rhs -= jc @ (a * sl)
            rhs -= jpp @ bs
            rhs[:-1] -= jcp[:-1] @ bs[1:]
            wr = self._solve_rest(s, rhs)
            back = jpp.transpose(-1, -2) @ wr
            back[1:] += jcp[:-1].transpose(-1, -2) @ wr[:-1]
            wl = sl - (a * (jc.transpose(-1, -2) @ wr) + b * back) / d
            o = out[:, s]
            e.rows_r.put(o, 2, wr)
            e.rows_l.put(o, 2, wl)

        _run_split(part, r.shape[1], self.workers)
        return out


def factor_structured(
    jac: KnotJacobian,
    elim: Elimination | None,
    reg: float,
    fallback_factor: float = 100.0,
    max_tries: int = 6,
    workers: int = 1,
    ws: Workspace | None = None,
    recursion: bool = True,
) -> StructuredFactor:
    """Factorise A = dC dC^T + reg I of jac with the eliminated rows ``elim`` taken out first.

    recursion: solve with the p-dimensional knot recursion (fewer, larger tensor operations: for
    small batches, where their count is the cost); else with the block sweeps of ``banded``
    (no preparation: for large batches, where the flops are).
    """
    if elim is None:
        rest = jac
        parts: dict[str, Tensor] = {}
    else:
        rest, parts = _reduce(jac, elim, reg, ws)
    chol = factor_gram(rest, reg, fallback_factor, max_tries, workers, ws)
    chol.workers = workers
    if recursion and rest.low_rank and chol.U is not None:
        return StructuredFactor(_Recursion.of(chol), None, elim, workers=workers, **parts)
    return StructuredFactor(None, chol, elim, workers=workers, **parts)


def _reduce(
    jac: KnotJacobian, e: Elimination, reg: float, ws: Workspace | None
) -> tuple[KnotJacobian, dict[str, Tensor]]:
    """J' = J_R F (module docstring) as a KnotJacobian of the kept rows, and the eliminated rows' data."""
    assert jac.prev_cols is not None
    cur, prev = jac.cur, jac.prev
    T, M, _, nv = cur.shape
    p = prev.shape[-1]
    nr = int(e.rows_r.numel())
    a = cur[:, :, e.rows_l.tensor, e.cur_col.tensor]  # (T, M, nL)
    b = prev[:, :, e.rows_l.tensor, e.prev_pos.tensor]
    zl = e.z_l.take(jac.z, -1)
    a2, b2 = a.square(), b.square()
    d = a2 + b2 + zl.square() + reg
    db = d - b2
    f11 = (db / d).sqrt()
    f21 = -(a * b) / (d * db).sqrt()
    f22 = ((d - a2 - b2) / db).sqrt()
    joint = (ws if ws is not None else Workspace()).get("jacobian_rest", (T, M, nr, nv + p), cur)
    cur_r, prev_r = joint[..., :nv], joint[..., nv:]
    if jac.joint is not None:
        e.rows_r.take_into(joint, 2, jac.joint)
    else:
        e.rows_r.take_into(cur_r, 2, cur)
        e.rows_r.take_into(prev_r, 2, prev)
    jc = e.cur_col.take(cur_r, -1)  # (T, M, nR, nL), copies of the original entries
    jpp = e.prev_pos.take(prev_r, -1)
    jcp = e.prev_col.take(cur_r, -1)
    e.prev_pos.put(prev_r, -1, jpp * f11[:, :, None] + jc * f21[:, :, None])
    e.cur_col.put(cur_r, -1, jc * f22[:, :, None])
    if T > 1:
        e.prev_col.put(cur_r[:-1], -1, jcp[:-1] * f11[1:, :, None])
    rest = KnotJacobian(
        cur=cur_r,
        prev=prev_r,
        z=e.z_r.take(jac.z, -1),
        ne=e.ne_r,
        prev_cols=jac.prev_cols,
        joint=joint,
    )
    return rest, {"a": a, "b": b, "d": d, "jc": jc, "jpp": jpp, "jcp": jcp}
