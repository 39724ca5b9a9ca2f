"""Linear algebra of knot-structured constraints: block-bidiagonal Jacobians, block-tridiagonal Gram.

The stacked constraint vector of one particle is ``C = [c_0; ...; c_{T-1}]`` with
``c_t = [eq_t (ne); ineq_t + z_t^2 / 2 (ni)]`` (m = ne + ni rows per knot). The
variables of knot t are ``y_t = [x_t (nv); z_t (ni)]``. Row block t depends on
``x_{t-1}``, ``x_t`` and ``z_t`` only, so with

    cur[t]  = d c_t / d x_t      (m, nv)
    prev[t] = d c_t / d x_{t-1}  (m, nv), prev[0] unused (the start state is data)
    d c_t / d z_t = [0; diag(z_t)]

the Jacobian ``dC`` is block bidiagonal and the Gram matrix ``A = dC dC^T + reg I``
block tridiagonal:

    A[t, t]   = cur[t] cur[t]^T + prev[t] prev[t]^T + diag(0, z_t^2) + reg I
    A[t, t-1] = prev[t] cur[t-1]^T

The slack columns are never materialised. ``A`` is factorised by block Cholesky over
the knots (T sequential steps, each batched over all M particles, and with many
particles split over threads: see ``_run_split``); the projector
``P = I - dC^T A^{-1} dC`` is only ever applied to vectors. The solver passes a
``Workspace`` so that the big per-iteration buffers are reused instead of reallocated.

Layout: knot-major, ``(T, M, ...)`` with M = all particles of all problems, so that the
blocks of one knot, and the pairs (knot t, knot t-1), are contiguous slices and every
product is one batched matmul without copies. Right-hand sides carry a trailing column
dimension K: ``(T, M, m, K)``.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, Union

import torch
from torch import Tensor

if TYPE_CHECKING:
    from avo_core.solver.structured import CompactJacobian

log = logging.getLogger(__name__)


class FactorizationError(RuntimeError):
    """The Gram matrix could not be factorised even with the largest regularisation."""


class Workspace:
    """Buffers kept from one solver iteration to the next, by name.

    The big per-iteration tensors (the knot-major Jacobian, the Gram blocks and their
    factor: some 80-90 MB each at 32 problems x 8 particles) are above glibc's largest mmap
    threshold (32 MB), so each fresh one is new memory from the kernel, zeroed and faulted
    in page by page on first write: filling a fresh 81 MB buffer took 21 ms here, filling a
    reused one 5 ms. Reusing the same buffer every iteration keeps its pages mapped.

    A buffer handed out under a name is valid until the next ``get`` of that name.
    """

    def __init__(self) -> None:
        self._bufs: dict[str, Tensor] = {}

    def get(
        self,
        name: str,
        shape: tuple[int, ...],
        like: Tensor,
        dtype: torch.dtype | None = None,
        col_major: bool = False,
    ) -> Tensor:
        """An uninitialised buffer (shape, dtype or like's, on like's device).

        col_major: its matrices (last two dims) are column-major. LAPACK works on column-major
        matrices: ``cholesky_ex`` and ``solve_triangular`` write into such an ``out=`` in
        place, where a row-major one costs them a temporary and a copy.
        """
        dtype = like.dtype if dtype is None else dtype
        stored = (*shape[:-2], shape[-1], shape[-2]) if col_major else tuple(shape)
        key = f"{name}/{'F' if col_major else 'C'}"
        buf = self._bufs.get(key)
        if buf is None or tuple(buf.shape) != stored or buf.dtype != dtype or buf.device != like.device:
            buf = torch.empty(stored, dtype=dtype, device=like.device)
            self._bufs[key] = buf
        return buf.transpose(-1, -2) if col_major else buf


def _buffer(
    ws: Workspace | None, name: str, shape: tuple[int, ...], like: Tensor, col_major: bool = False
) -> Tensor:
    """A buffer from ws, or (no workspace) a fresh one of the same layout."""
    return (ws if ws is not None else Workspace()).get(name, shape, like, col_major=col_major)


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _forget_pools() -> None:
    # A forked child has the parent's executors but none of their threads: it must make its own.
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):  # POSIX
    os.register_at_fork(after_in_child=_forget_pools)


def _pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` linear-algebra threads, started on first use.

    Each worker runs its kernels on one thread (the workers already share the cores; kernels
    that each fan out over all of them run slower). torch keeps the thread count it was last
    given process-wide and every new thread starts with it, so all workers are started and
    set before the caller's count is put back.
    """
    with _POOLS_LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            before = torch.get_num_threads()
            pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="avo-linalg")
            started = threading.Barrier(workers)
            for f in [pool.submit(_start_worker, started) for _ in range(workers)]:
                f.result()
            torch.set_num_threads(before)
            _POOLS[workers] = pool
        return pool


def _start_worker(started: threading.Barrier) -> None:
    torch.set_num_threads(1)
    torch.ones(1 << 16).sum()  # a parallel kernel: fixes this thread's count before it is put back
    started.wait()  # one task per thread: every worker thread is started before any returns


def _chunks(M: int, workers: int) -> list[slice]:
    """Split the particle dimension M into at most ``workers`` near-equal contiguous slices."""
    n = max(1, min(int(workers), M))
    bounds = [round(i * M / n) for i in range(n + 1)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _run_split(fn: Callable[[slice], None], M: int, workers: int) -> None:
    """fn(s) for the slices of M, concurrently on ``workers`` threads (inline when 1).

    The knot recursions of the block Cholesky are sequential, and torch runs their batched
    LAPACK calls (potrf, trsm) one matrix after another on one core: slices of the
    particles on separate threads (torch releases the GIL inside its kernels) use the other
    cores. Particles are independent, so the result does not depend on the split. The
    caller's grad and inference modes (thread-local in torch) hold in the workers too; an
    error in one slice is raised once every slice has stopped.
    """
    parts = _chunks(M, workers)
    if len(parts) == 1:
        fn(parts[0])
        return
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def run(sl: slice) -> None:
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            fn(sl)

    futures = [_pool(workers).submit(run, sl) for sl in parts]
    wait(futures)
    for f in futures:
        f.result()


@dataclass
class KnotJacobian:
    """Block-bidiagonal Jacobian of the slack-augmented constraints, knot-major.

    cur:  (T, M, m, nv)  d c_t / d x_t
    prev: (T, M, m, p)   d c_t / d x_{t-1}[prev_cols] (block 0 is ignored)
    z:    (T, M, ni)     slack variables; d c_t / d z_t = [0; diag(z_t)]
    ne:   number of equality rows per knot (the first ne of the m rows)
    prev_cols: (p,) the columns of x_{t-1} the rows depend on (None: all nv, p = nv).
        With p < nv the coupling blocks A[t, t-1] have rank <= p and are kept factored.
    joint: optional (T, M, m, nv + p) buffer [cur | prev] of which cur and prev are views; the
        diagonal Gram blocks are then one product joint joint^T (prev[0] must be zero).
    """

    cur: Tensor
    prev: Tensor
    z: Tensor
    ne: int
    prev_cols: Tensor | None = None
    joint: Tensor | None = None

    def __post_init__(self) -> None:
        # A contiguous run of columns is handled by slicing (views) instead of gathers.
        self._span: slice | None = None
        if self.prev_cols is not None and self.prev_cols.numel():
            c = self.prev_cols
            lo, n = int(c[0]), int(c.numel())
            if int(c[-1]) - lo + 1 == n and bool((c[1:] - c[:-1] == 1).all()):
                self._span = slice(lo, lo + n)

    def _pick(self, t: Tensor, dim: int) -> Tensor:
        """t restricted to the coupled columns along dim."""
        if self.prev_cols is None:
            return t
        if self._span is not None:
            return t.narrow(dim, self._span.start, self._span.stop - self._span.start)
        return t.index_select(dim, self.prev_cols)

    def _cur_prev_cols(self) -> Tensor:
        """cur restricted to the coupled columns, (T, M, m, p)."""
        return self._pick(self.cur, -1)

    @property
    def low_rank(self) -> bool:
        """Whether the coupling blocks are kept as low-rank factors (p <= m / 2)."""
        return self.prev_cols is not None and 2 * self.prev.shape[-1] <= self.rows

    @property
    def horizon(self) -> int:
        return self.cur.shape[0]

    @property
    def particles(self) -> int:
        return self.cur.shape[1]

    @property
    def nv(self) -> int:
        return self.cur.shape[-1]

    @property
    def rows(self) -> int:
        return self.cur.shape[-2]

    def select(self, index: Tensor) -> KnotJacobian:
        """The particles ``index`` (M',) of the batch."""
        if self.joint is not None:
            joint = self.joint[:, index]
            nv = self.cur.shape[-1]
            return KnotJacobian(
                joint[..., :nv], joint[..., nv:], self.z[:, index], self.ne, self.prev_cols, joint
            )
        return KnotJacobian(
            self.cur[:, index], self.prev[:, index], self.z[:, index], self.ne, self.prev_cols
        )

    def jvp(self, vx: Tensor, vz: Tensor | None = None) -> Tensor:
        """dC v for v = (vx (T, M, nv, K), vz (T, M, ni, K) or None = 0) -> (T, M, m, K)."""
        out = self.cur @ vx
        if self.horizon > 1:
            out[1:] += self.prev[1:] @ self._pick(vx[:-1], -2)
        if vz is not None:
            out[:, :, self.ne :, :] += self.z.unsqueeze(-1) * vz
        return out

    def vjp(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """dC^T w for w (T, M, m, K) -> (gx (T, M, nv, K), gz (T, M, ni, K))."""
        gx = self.cur.transpose(-1, -2) @ w
        if self.horizon > 1:
            g_prev = self.prev[1:].transpose(-1, -2) @ w[1:]
            if self.prev_cols is None:
                gx[:-1] += g_prev
            elif self._span is not None:
                gx[:-1, :, self._span] += g_prev
            else:
                gx[:-1].index_add_(-2, self.prev_cols, g_prev)
        gz = self.z.unsqueeze(-1) * w[:, :, self.ne :, :]
        return gx, gz

    def gram(self, reg: float | Tensor, ws: Workspace | None = None) -> tuple[Tensor, Tensor]:
        """Blocks of A = dC dC^T + reg I, reg a float or (M,) per particle.

        Returns diag (T, M, m, m) and sub (T-1, M, m, m) with sub[t-1] = A[t, t-1]; when
        ``low_rank``, sub is instead the right factor cur[t-1][:, prev_cols] (T-1, M, m, p) of
        A[t, t-1] = prev[t] sub[t-1]^T.
        """
        cur, prev = self.cur, self.prev
        T, M, m = cur.shape[0], cur.shape[1], self.rows
        diag = _buffer(ws, "gram", (T, M, m, m), cur)
        if self.joint is not None:  # [cur | prev] [cur | prev]^T, prev[0] = 0
            torch.matmul(self.joint, self.joint.transpose(-1, -2), out=diag)
        else:
            torch.matmul(cur, cur.transpose(-1, -2), out=diag)
            if self.horizon > 1:
                diag[1:] += prev[1:] @ prev[1:].transpose(-1, -2)
        if self.horizon > 1:
            right = self._cur_prev_cols()[:-1]
            sub = right if self.low_rank else prev[1:] @ right.transpose(-1, -2)
        else:
            sub = cur.new_zeros(0, *cur.shape[1:2], self.rows, self.rows)
        d = torch.diagonal(diag, dim1=-2, dim2=-1)  # (T, M, m), a view
        d[:, :, self.ne :] += self.z.square()
        reg_t = torch.as_tensor(reg, dtype=d.dtype, device=d.device).expand(d.shape[1])
        d += reg_t[None, :, None]
        return diag, sub


@dataclass
class BlockCholesky:
    """Block Cholesky factor of a symmetric positive definite block-tridiagonal matrix.

    A = L L^T with L block lower bidiagonal: diagonal blocks G[t] (lower triangular) and
    sub-diagonal blocks L[t, t-1] = WT[t-1]^T (stored transposed).
    G:   (T, M, m, m)
    WT:  (T-1, M, m, m); or, low rank, WT[t-1] = V[t-1] U[t]^T with V (T-1, M, m, p) stored in WT
         and U = the Jacobian's prev blocks (T, M, m, p)
    reg: (M,) regularisation actually used for each particle (after any fallback)
    workers: threads that :meth:`solve` splits the particles over (see ``factor_gram``)
    """

    G: Tensor
    WT: Tensor
    reg: Tensor
    U: Tensor | None = None
    workers: int = 1

    def select(self, index: Tensor) -> BlockCholesky:
        U = None if self.U is None else self.U[:, index]
        return BlockCholesky(self.G[:, index], self.WT[:, index], self.reg[index], U, self.workers)

    def solve(self, r: Tensor) -> Tensor:
        """A^{-1} r for r (T, M, m, K) -> (T, M, m, K)."""
        y = _buffer(None, "solve", tuple(r.shape), r, col_major=True)
        U = self.U

        def part(s: slice) -> None:
            _solve_into(self.G[:, s], self.WT[:, s], None if U is None else U[:, s], r[:, s], y[:, s])

        _run_split(part, r.shape[1], self.workers)
        return y

    def project(self, jac: AnyJacobian, vx: Tensor, vz: Tensor | None) -> tuple[Tensor, Tensor]:
        """P v = v - dC^T A^{-1} dC v (see ``project``)."""
        assert isinstance(jac, KnotJacobian), "the dense factor works on the dense blocks"
        w = self.solve(jac.jvp(vx, vz))
        gx, gz = jac.vjp(w)
        px = vx - gx
        pz = -gz if vz is None else vz - gz
        return px, pz

    def project_solve(self, jac: AnyJacobian, vx: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """P (vx, 0) and dC^T A^{-1} r with one pair of sweeps (see ``project_solve``)."""
        assert isinstance(jac, KnotJacobian), "the dense factor works on the dense blocks"
        K = vx.shape[-1]
        w = self.solve(torch.cat([jac.jvp(vx), r], dim=-1))
        gx, gz = jac.vjp(w)
        return vx - gx[..., :K], -gz[..., :K], gx[..., K:], gz[..., K:]


def _solve_into(G: Tensor, WT: Tensor, U: Tensor | None, r: Tensor, y: Tensor) -> None:
    """The forward and backward block sweeps of BlockCholesky.solve, written into y."""
    T = G.shape[0]
    for t in range(T):
        if t == 0:
            rhs = r[t]
        elif U is None:
            rhs = torch.baddbmm(r[t], WT[t - 1].transpose(-1, -2), y[t - 1], alpha=-1.0)
        else:  # L[t, t-1] = U[t] V[t-1]^T
            rhs = torch.baddbmm(r[t], U[t], WT[t - 1].transpose(-1, -2) @ y[t - 1], alpha=-1.0)
        torch.linalg.solve_triangular(G[t], rhs, upper=False, out=y[t])
    u = y  # overwritten in place from the last knot backwards
    for t in range(T - 1, -1, -1):
        if t == T - 1:
            rhs = y[t]
        elif U is None:
            rhs = torch.baddbmm(y[t], WT[t], u[t + 1], alpha=-1.0)
        else:
            rhs = torch.baddbmm(y[t], WT[t], U[t + 1].transpose(-1, -2) @ u[t + 1], alpha=-1.0)
        torch.linalg.solve_triangular(G[t].transpose(-1, -2), rhs, upper=True, out=u[t])


def _factor_once(
    diag: Tensor, sub: Tensor, U: Tensor | None = None, workers: int = 1, ws: Workspace | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """One block-Cholesky pass. Returns (G, WT, ok (M,) bool).

    Low rank (U given, sub = the right factors R): A[t, t-1] = U[t] R[t-1]^T, so
    L[t, t-1] = U[t] V^T with V = G[t-1]^{-1} R[t-1], stored in WT.
    """
    G = _buffer(ws, "factor", tuple(diag.shape), diag, col_major=True)
    WT = _buffer(ws, "factor_sub", tuple(sub.shape), sub, col_major=True)
    ok = torch.ones(diag.shape[1], dtype=torch.bool, device=diag.device)

    def part(s: slice) -> None:
        _factor_into(diag[:, s], sub[:, s], None if U is None else U[:, s], G[:, s], WT[:, s], ok[s])

    _run_split(part, diag.shape[1], workers)
    return G, WT, ok


def _factor_into(diag: Tensor, sub: Tensor, U: Tensor | None, G: Tensor, WT: Tensor, ok: Tensor) -> None:
    """The knot recursion of _factor_once on one slice of the particles, written into G, WT and ok."""
    T = diag.shape[0]
    info = torch.empty(diag.shape[1], dtype=torch.int32, device=diag.device)
    for t in range(T):
        S = diag[t]
        if t > 0:
            if U is None:
                # L[t, t-1] G[t-1]^T = A[t, t-1]  <=>  G[t-1] WT = A[t, t-1]^T with WT = L[t, t-1]^T
                torch.linalg.solve_triangular(
                    G[t - 1], sub[t - 1].transpose(-1, -2), upper=False, out=WT[t - 1]
                )
                S = torch.baddbmm(S, WT[t - 1].transpose(-1, -2), WT[t - 1], alpha=-1.0)
            else:
                V = torch.linalg.solve_triangular(G[t - 1], sub[t - 1], upper=False, out=WT[t - 1])
                core = V.transpose(-1, -2) @ V  # (M, p, p)
                S = torch.baddbmm(S, U[t] @ core, U[t].transpose(-1, -2), alpha=-1.0)
        torch.linalg.cholesky_ex(S, out=(G[t], info))
        ok &= info == 0


def factor_gram(
    jac: KnotJacobian,
    reg: float,
    fallback_factor: float = 100.0,
    max_tries: int = 6,
    workers: int = 1,
    ws: Workspace | None = None,
) -> BlockCholesky:
    """Factorise A = dC dC^T + reg I for every particle.

    workers: threads the particles are split over for the knot recursion (and, through the
    returned factor, for its solves); 1 runs everything in the calling thread.
    ws: where the Gram blocks and the factor are kept between calls (the factor is then
    valid until the next call with the same workspace).

    Where a factorisation fails numerically (A is positive definite in exact arithmetic,
    so only rounding can break it), that particle is refactorised with the
    regularisation multiplied by ``fallback_factor``, up to ``max_tries`` times; each
    fallback is logged. Raises FactorizationError when that is not enough.
    """
    M = jac.cur.shape[1]
    regs = torch.full((M,), float(reg), dtype=jac.cur.dtype, device=jac.cur.device)
    diag, sub = jac.gram(regs, ws)
    U = jac.prev if jac.low_rank else None
    G, WT, ok = _factor_once(diag, sub, U, workers, ws)
    tries = 0
    while not bool(ok.all()):
        bad = (~ok).nonzero().squeeze(-1)
        if tries >= max_tries:
            raise FactorizationError(
                f"CSVTO: dC dC^T + reg I could not be factorised for particle {int(bad[0])} even with "
                f"regularisation {float(regs[bad[0]]):.3g}; the constraint Jacobian is probably "
                "badly scaled (rows many orders of magnitude apart): rescale the constraints"
            )
        tries += 1
        regs[bad] *= fallback_factor
        sel = jac.select(bad)
        d2, s2 = sel.gram(regs[bad])
        G2, W2, ok2 = _factor_once(d2, s2, sel.prev if sel.low_rank else None, workers)
        G[:, bad] = G2
        WT[:, bad] = W2
        ok[bad] = ok2
        log.warning(
            "CSVTO: Cholesky of dC dC^T failed for %d particle(s); retried with regularisation x%g "
            "(try %d of %d)",
            int(bad.numel()),
            fallback_factor,
            tries,
            max_tries,
        )
    return BlockCholesky(G=G, WT=WT, reg=regs, U=U, workers=workers)


# The dense blocks, or (the structured path on the CPU) the declared entries only.
AnyJacobian = Union[KnotJacobian, "CompactJacobian"]


class Factor(Protocol):
    """What the solver needs of a factor of A: BlockCholesky, or structured.StructuredFactor."""

    reg: Tensor

    def project(self, jac: AnyJacobian, vx: Tensor, vz: Tensor | None) -> tuple[Tensor, Tensor]: ...

    def project_solve(
        self, jac: AnyJacobian, vx: Tensor, r: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]: ...


def project(jac: AnyJacobian, chol: Factor, vx: Tensor, vz: Tensor | None) -> tuple[Tensor, Tensor]:
    """Tangent projection P v = v - dC^T A^{-1} dC v, matrix-free.

    vx (T, M, nv, K), vz (T, M, ni, K) or None (= 0) -> (Pv_x, Pv_z) of the same shapes.
    """
    return chol.project(jac, vx, vz)


def project_solve(
    jac: AnyJacobian, chol: Factor, vx: Tensor, r: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """P (vx, 0) and dC^T A^{-1} r together (one pass of solves): (Pv_x, Pv_z, g_x, g_z).

    vx (T, M, nv, K), r (T, M, m, K') -> (T, M, nv, K), (T, M, ni, K), (T, M, nv, K'), (T, M, ni, K').
    """
    return chol.project_solve(jac, vx, r)


def dense_jacobian(jac: KnotJacobian) -> Tensor:
    """The full dC (M, T*m, T*(nv+ni)) as a dense matrix, for tests and diagnostics only."""
    cur, prev, z = jac.cur, jac.prev, jac.z
    T, M, m, nv = cur.shape
    ni = z.shape[-1]
    ny = nv + ni
    D = cur.new_zeros(M, T * m, T * ny)
    for t in range(T):
        r = slice(t * m, (t + 1) * m)
        D[:, r, t * ny : t * ny + nv] = cur[t]
        D[:, r, t * ny + nv : (t + 1) * ny][:, jac.ne :, :] = torch.diag_embed(z[t])
        if t > 0:
            cols = torch.arange(nv) if jac.prev_cols is None else jac.prev_cols.cpu()
            D[:, r, (t - 1) * ny + cols] = prev[t]
    return D
