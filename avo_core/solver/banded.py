"""Linear algebra of knot-structured constraints: block-bidiagonal Jacobians, block-tridiagonal Gram.

The stacked constraint vector of one particle is ``C = [c_0; ...; c_{T-1}]`` with
``c_t = [eq_t (ne); ineq_t + z_t^2 / 2 (ni)]`` (m = ne + ni rows per knot). The
variables of knot t are ``y_t = [x_t (nv); z_t (ni)]``. Row block t depends on
``x_{t-1}``, ``x_t`` and ``z_t`` only, so with

    cur[t]  = d c_t / d x_t      (m, nv)
    prev[t] = d c_t / d x_{t-1}  (m, nv), prev[0] = 0
    d c_t / d z_t = [0; diag(z_t)]

the Jacobian ``dC`` is block bidiagonal and the Gram matrix ``A = dC dC^T + reg I``
block tridiagonal:

    A[t, t]   = cur[t] cur[t]^T + prev[t] prev[t]^T + diag(0, z_t^2) + reg I
    A[t, t-1] = prev[t] cur[t-1]^T

The slack columns are never materialised. ``A`` is factorised by block Cholesky over
the knots (T sequential steps, each batched over all particles); the projector
``P = I - dC^T A^{-1} dC`` is only ever applied to vectors.

Leading dimensions ``(...)`` are any batch shape (the solver uses ``(B, N)``);
right-hand sides carry a trailing column dimension K: ``(..., T, m, K)``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

log = logging.getLogger(__name__)


class FactorizationError(RuntimeError):
    """The Gram matrix could not be factorised even with the largest regularisation."""


@dataclass
class KnotJacobian:
    """Block-bidiagonal Jacobian of the slack-augmented constraints.

    cur:  (..., T, m, nv)  d c_t / d x_t
    prev: (..., T, m, nv)  d c_t / d x_{t-1} (block 0 is ignored: the start state is data)
    z:    (..., T, ni)     slack variables; d c_t / d z_t = [0; diag(z_t)]
    ne:   number of equality rows per knot (the first ne of the m rows)
    """

    cur: Tensor
    prev: Tensor
    z: Tensor
    ne: int

    @property
    def horizon(self) -> int:
        return self.cur.shape[-3]

    @property
    def rows(self) -> int:
        return self.cur.shape[-2]

    def select(self, index: Tensor) -> KnotJacobian:
        """Gather particles along the second batch dimension: index (B, N') -> leading (B, N')."""
        return KnotJacobian(
            cur=_gather_particles(self.cur, index),
            prev=_gather_particles(self.prev, index),
            z=_gather_particles(self.z, index),
            ne=self.ne,
        )

    def jvp(self, vx: Tensor, vz: Tensor | None = None) -> Tensor:
        """dC v for v = (vx (..., T, nv, K), vz (..., T, ni, K) or None = 0) -> (..., T, m, K)."""
        out = self.cur @ vx
        if self.horizon > 1:
            out[..., 1:, :, :] += self.prev[..., 1:, :, :] @ vx[..., :-1, :, :]
        if vz is not None:
            out[..., self.ne :, :] += self.z.unsqueeze(-1) * vz
        return out

    def vjp(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """dC^T w for w (..., T, m, K) -> (gx (..., T, nv, K), gz (..., T, ni, K))."""
        gx = self.cur.transpose(-1, -2) @ w
        if self.horizon > 1:
            gx[..., :-1, :, :] += self.prev[..., 1:, :, :].transpose(-1, -2) @ w[..., 1:, :, :]
        gz = self.z.unsqueeze(-1) * w[..., self.ne :, :]
        return gx, gz

    def gram(self, reg: float | Tensor) -> tuple[Tensor, Tensor]:
        """Blocks of A = dC dC^T + reg I.

        reg: a float or a tensor broadcastable to the leading shape (...).
        Returns diag (..., T, m, m) and sub (..., T-1, m, m) with sub[t-1] = A[t, t-1].
        """
        cur, prev = self.cur, self.prev
        diag = cur @ cur.transpose(-1, -2)
        if self.horizon > 1:
            diag[..., 1:, :, :] += prev[..., 1:, :, :] @ prev[..., 1:, :, :].transpose(-1, -2)
            sub = prev[..., 1:, :, :] @ cur[..., :-1, :, :].transpose(-1, -2)
        else:
            sub = cur.new_zeros(*cur.shape[:-3], 0, self.rows, self.rows)
        d = torch.diagonal(diag, dim1=-2, dim2=-1)
        d[..., self.ne :] += self.z.square()
        reg_t = torch.as_tensor(reg, dtype=cur.dtype, device=cur.device)
        d += reg_t.reshape(*reg_t.shape, *([1] * (d.dim() - reg_t.dim())))
        return diag, sub


def _gather_particles(t: Tensor, index: Tensor) -> Tensor:
    """t (B, N, ...), index (B, N') -> (B, N', ...)."""
    idx = index.reshape(*index.shape, *([1] * (t.dim() - 2))).expand(*index.shape, *t.shape[2:])
    return torch.gather(t, 1, idx)


@dataclass
class BlockCholesky:
    """Block Cholesky factor of a symmetric positive definite block-tridiagonal matrix.

    A = L L^T with L block lower bidiagonal: diagonal blocks G[t] (lower triangular) and
    sub-diagonal blocks W[t-1] = L[t, t-1].
    G:   (..., T, m, m)
    W:   (..., T-1, m, m)
    reg: (...) regularisation actually used for each matrix (after any fallback)
    """

    G: Tensor
    W: Tensor
    reg: Tensor

    def select(self, index: Tensor) -> BlockCholesky:
        return BlockCholesky(
            G=_gather_particles(self.G, index),
            W=_gather_particles(self.W, index),
            reg=_gather_particles(self.reg, index),
        )

    def solve(self, r: Tensor) -> Tensor:
        """A^{-1} r for r (..., T, m, K) -> (..., T, m, K)."""
        G, W = self.G, self.W
        T = G.shape[-3]
        ys: list[Tensor] = []
        prev_y: Tensor | None = None
        for t in range(T):
            rhs = r[..., t, :, :]
            if prev_y is not None:
                rhs = rhs - W[..., t - 1, :, :] @ prev_y
            prev_y = torch.linalg.solve_triangular(G[..., t, :, :], rhs, upper=False)
            ys.append(prev_y)
        us: list[Tensor] = [ys[0]] * T
        nxt: Tensor | None = None
        for t in range(T - 1, -1, -1):
            rhs = ys[t]
            if nxt is not None:
                rhs = rhs - W[..., t, :, :].transpose(-1, -2) @ nxt
            nxt = torch.linalg.solve_triangular(G[..., t, :, :].transpose(-1, -2), rhs, upper=True)
            us[t] = nxt
        return torch.stack(us, dim=-3)


def _factor_once(diag: Tensor, sub: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One block-Cholesky pass. Returns (G, W, ok (...) bool)."""
    T = diag.shape[-3]
    Gs: list[Tensor] = []
    Ws: list[Tensor] = []
    ok = torch.ones(diag.shape[:-3], dtype=torch.bool, device=diag.device)
    for t in range(T):
        S = diag[..., t, :, :]
        if t > 0:
            # W L^T = A[t, t-1]  <=>  G[t-1] W^T = A[t, t-1]^T
            Wt = torch.linalg.solve_triangular(
                Gs[-1], sub[..., t - 1, :, :].transpose(-1, -2), upper=False
            ).transpose(-1, -2)
            Ws.append(Wt)
            S = S - Wt @ Wt.transpose(-1, -2)
        Gt, info = torch.linalg.cholesky_ex(S)
        ok &= info == 0
        Gs.append(Gt)
    G = torch.stack(Gs, dim=-3)
    if Ws:
        W = torch.stack(Ws, dim=-3)
    else:
        W = diag.new_zeros(*diag.shape[:-3], 0, *diag.shape[-2:])
    return G, W, ok


def factor_gram(
    jac: KnotJacobian, reg: float, fallback_factor: float = 100.0, max_tries: int = 6
) -> BlockCholesky:
    """Factorise A = dC dC^T + reg I for every particle.

    Where a factorisation fails numerically (A is positive definite in exact arithmetic,
    so only rounding can break it), that particle is refactorised with the
    regularisation multiplied by ``fallback_factor``, up to ``max_tries`` times; each
    fallback is logged. Raises FactorizationError when that is not enough.
    """
    lead = jac.cur.shape[:-3]
    regs = torch.full(lead, float(reg), dtype=jac.cur.dtype, device=jac.cur.device)
    diag, sub = jac.gram(regs)
    G, W, ok = _factor_once(diag, sub)
    tries = 0
    while not bool(ok.all()):
        if tries >= max_tries:
            bad = (~ok).nonzero()[0].tolist()
            raise FactorizationError(
                f"CSVTO: dC dC^T + reg I could not be factorised for particle {tuple(bad)} even with "
                f"regularisation {float(regs[tuple(bad)]):.3g}; the constraint Jacobian is probably "
                "badly scaled (rows many orders of magnitude apart): rescale the constraints"
            )
        tries += 1
        bad_mask = ~ok
        regs = torch.where(bad_mask, regs * fallback_factor, regs)
        idx = bad_mask.nonzero(as_tuple=True)
        sub_jac = KnotJacobian(jac.cur[idx], jac.prev[idx], jac.z[idx], jac.ne)
        d2, s2 = sub_jac.gram(regs[idx])
        G2, W2, ok2 = _factor_once(d2, s2)
        G = G.clone()
        W = W.clone()
        G[idx] = G2
        W[idx] = W2
        ok = ok.clone()
        ok[idx] = ok2
        log.warning(
            "CSVTO: Cholesky of dC dC^T failed for %d particle(s); retried with regularisation x%g "
            "(try %d of %d)",
            int(bad_mask.sum()),
            fallback_factor,
            tries,
            max_tries,
        )
    return BlockCholesky(G=G, W=W, reg=regs)


def project(jac: KnotJacobian, chol: BlockCholesky, vx: Tensor, vz: Tensor | None) -> tuple[Tensor, Tensor]:
    """Tangent projection P v = v - dC^T A^{-1} dC v, matrix-free.

    vx (..., T, nv, K), vz (..., T, ni, K) or None (= 0) -> (Pv_x, Pv_z) of the same shapes.
    """
    w = chol.solve(jac.jvp(vx, vz))
    gx, gz = jac.vjp(w)
    px = vx - gx
    pz = -gz if vz is None else vz - gz
    return px, pz


def dense_jacobian(jac: KnotJacobian) -> Tensor:
    """The full dC (..., T*m, T*(nv+ni)) as a dense matrix, for tests and diagnostics only."""
    cur, prev, z = jac.cur, jac.prev, jac.z
    T, m, nv = cur.shape[-3:]
    ni = z.shape[-1]
    ny = nv + ni
    lead = cur.shape[:-3]
    D = cur.new_zeros(*lead, T * m, T * ny)
    for t in range(T):
        r = slice(t * m, (t + 1) * m)
        D[..., r, t * ny : t * ny + nv] = cur[..., t, :, :]
        D[..., r, t * ny + nv : (t + 1) * ny][..., jac.ne :, :] = torch.diag_embed(z[..., t, :])
        if t > 0:
            D[..., r, (t - 1) * ny : (t - 1) * ny + nv] = prev[..., t, :, :]
    return D
