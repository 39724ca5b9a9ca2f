"""CSVTO: constrained Stein variational trajectory optimisation, batched over problems x particles.

One call: ``CSVTO(cfg["solver"]).solve(problem, iterations, ...)``. Each particle is a
trajectory ``x (T, nv)`` plus one squared slack per inequality row, ``z (T, ni)``; the
stacked constraints are ``C = [eq; ineq + z^2 / 2]``. Per iteration, for every particle i
(docs/FORMULATION.md section 5):

    A_i   = dC_i dC_i^T + reg I                      (float64; solver.linalg: structured
                                                      factorises I + J^T D^-1 J instead, dense
                                                      A by block Cholesky over knots)
    P_i v = v - dC_i^T A_i^{-1} dC_i v               (applied matrix-free)
    xi_i  = dC_i^T A_i^{-1} C_i                      (Gauss-Newton return to the constraints)
    phi_i = 1/N sum_j P_i P_j [gamma k_ji (-grad J_j) + grad_{x_j} k_ji]
    d_i   = -alpha_J phi_i + alpha_C xi_i,  |d_i| <= clip,  y_i <- y_i - step_size d_i,

then x is clamped to the problem's bounds and z to +-slack_clamp. The RBF kernel
``k = exp(-|x - x'|^2 / h)`` acts on the whole flattened trajectory x (not the slacks),
``h = median_{i<j} |x_i - x_j|^2 / log N + eps``. All B problems and N particles go
through each step as one tensor pass; problem b draws its random numbers only from
``generators[b]``, so a batched solve equals B separate solves with the same seeds.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from avo_core.solver.banded import (
    BlockCholesky,
    KnotJacobian,
    Workspace,
    _run_split,
    factor_gram,
    project,
    project_solve,
)
from avo_core.solver.problem import Evaluation, ExtraCost, Initializer, TrajectoryProblem
from avo_core.solver.structured import (
    CompactJacobian,
    Pattern,
    StructuredFactor,
    _kernels,
    check_sparsity,
    factor_structured,
    plan_pattern,
)

if TYPE_CHECKING:
    from avo_core.config.schema import Solver as SolverSettings

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


class NonFiniteError(FloatingPointError):
    """A cost or constraint value (or derivative) of the problem is NaN or infinite."""


@dataclass
class SolveResult:
    """Outcome of one solve, B problems x N particles.

    particles:   (B, N, T, nv)  final trajectories (in the problem's dtype)
    slacks:      (B, N, T, ni)  final squared-slack variables
    best:        (B, T, nv)     lowest-penalty particle of each problem
    best_index:  (B,)
    penalties:   (B, N)         J + penalty_weight * violation, the ranking used for `best`
    cost:        (B, N)         total cost (problem + extra costs)
    violation:   (B, N)         sum |eq| + sum max(ineq, 0)
    history:     name -> (iterations + 1, B): row k is the state before step k, the last row
                 the final state. Names: cost_mean, cost_min, violation_max (worst single
                 row over particles), violation_mean (mean over particles and rows).
    fallbacks:   number of particle-iterations whose Cholesky needed more regularisation
    timing:      seconds: total, evaluate (problem + extra costs), solver (the rest), extra:
                 the part of evaluate spent in the extra cost terms (with adding them in), and
                 factor: the part of solver spent forming and factorising dC dC^T (on a GPU
                 indicative only: the success check synchronises, so it also absorbs kernels
                 queued before)
    """

    particles: Tensor
    slacks: Tensor
    best: Tensor
    best_index: Tensor
    penalties: Tensor
    cost: Tensor
    violation: Tensor
    history: dict[str, Tensor]
    fallbacks: int = 0
    timing: dict[str, float] = field(default_factory=dict)


def make_generators(seeds: Sequence[int], device: torch.device | str = "cpu") -> list[torch.Generator]:
    """One torch.Generator per problem, seeded with seeds[b]."""
    gens = []
    for s in seeds:
        g = torch.Generator(device=torch.device(device))
        g.manual_seed(int(s))
        gens.append(g)
    return gens


def shift_particles(x: Tensor) -> Tensor:
    """Warm start for the shrinking horizon: drop the executed first knot.

    x (B, N, T, nv) -> (B, N, T-1, nv). The caller rebuilds the problem for the measured
    start state with horizon T-1 and passes the result as ``x0``.
    """
    if x.dim() != 4:
        raise ValueError(f"shift_particles: expected particles (B, N, T, nv), got shape {tuple(x.shape)}")
    if x.shape[2] < 2:
        raise ValueError("shift_particles: horizon is 1, nothing is left after the executed knot")
    return x[:, :, 1:].clone()


def budget_iterations(cfg: Mapping[str, Any], budget: str, subtask: str, online: bool) -> int:
    """Iterations for a solve: cfg["budgets"][budget][subtask]["online" or "first"]."""
    budgets = cfg["budgets"]
    if budget not in budgets:
        raise KeyError(f"solver budget '{budget}' unknown; known: {', '.join(sorted(budgets))}")
    per = budgets[budget]
    if subtask not in per:
        raise KeyError(
            f"solver budget '{budget}' has no sub-task '{subtask}'; known: {', '.join(sorted(per))}"
        )
    return int(per[subtask]["online" if online else "first"])


class CSVTO:
    """The solver. Construct from ``cfg["solver"]`` (or its typed view, :class:`SolverSettings`;
    a dict is checked against the schema: ConfigError naming the key); call :meth:`solve`.

    device: where the particles and all solver tensors live. dtype: the particles' and
    slacks' storage dtype between iterations; the linear algebra and the step are computed
    in ``cfg["linalg_dtype"]`` (float64) whatever dtype is, and the problem is evaluated in
    its own dtype.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any] | SolverSettings,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float64,
    ) -> None:
        from avo_core.config import section
        from avo_core.config.schema import Solver

        settings: SolverSettings = cfg if isinstance(cfg, Solver) else section(cfg, "solver")
        self.settings = settings
        self.device = torch.device(device)
        self.dtype = dtype
        self.step_size = settings.step_size
        self.alpha_J = settings.alpha_J
        self.alpha_C = settings.alpha_C
        self.num_particles = settings.num_particles
        self.bandwidth_eps = settings.kernel.bandwidth_eps
        self.anneal_above = settings.gamma.anneal_above
        self.clip = settings.clip.max_norm
        self.clip_per = settings.clip.per
        self.slack_clamp = settings.slack_clamp
        self.reg = settings.regularisation
        self.fallback_factor = settings.fallback.factor
        self.fallback_tries = settings.fallback.max_tries
        self.penalty_weight = settings.penalty_weight
        self.resample_temperature = settings.resample.temperature
        self.resample_noise = settings.resample.noise_std
        self.seed = settings.seed
        self.freeze_at_bounds = settings.freeze_at_bounds
        self.threads = settings.linalg_threads.count
        self.split_min = settings.linalg_threads.min_particles
        self.ldtype = _DTYPES[settings.linalg_dtype]
        self.linalg = settings.linalg
        self.check_sparsity = settings.check_sparsity
        self._compact: Pattern | None = None  # set per solve (solve)
        self._threads_now = 0  # linalg_threads.count of the solve under way, 0 "torch's" resolved

    # ------------------------------------------------------------------ public API
    def solve(
        self,
        problem: TrajectoryProblem,
        iterations: int,
        x0: Tensor | None = None,
        generators: Sequence[torch.Generator] | None = None,
        extra_costs: Sequence[ExtraCost] = (),
        initializer: Initializer | None = None,
        resample: bool = False,
        num_particles: int | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> SolveResult:
        """Run ``iterations`` CSVTO steps on B problems x N particles.

        x0:          warm start (B, N, T, nv); else ``initializer`` or the problem's default
        generators:  one torch.Generator per problem (default: seeded cfg seed + b)
        extra_costs: additional cost terms x -> (cost (B, N), grad (B, N, T, nv))
        resample:    resample by penalty and add tangent-projected noise first (online steps)
        stop:        checked before each iteration; when it returns True the solve ends there and
                     returns the particles so far (an anytime solve: fewer rows of ``history``)
        """
        t_start = time.perf_counter()
        self._eval_s = 0.0
        self._extra_s = 0.0
        self._factor_s = 0.0
        ws = Workspace()  # this solve's reused iteration buffers (a local: solves may run concurrently)
        declared = getattr(problem, "prev_columns", None)
        self._prev_columns = (
            None
            if declared is None
            else torch.as_tensor(list(declared), dtype=torch.long, device=self.device)
        )
        B, T = int(problem.batch_size), int(problem.horizon)
        nv = int(problem.knot_dim)
        self._sparsity = getattr(problem, "sparsity", None)
        self._pattern: tuple[tuple[int, ...] | None, Pattern] | None = None  # by coupled columns
        # The structured path on the CPU reads the Jacobian's declared entries only: a problem
        # that can write just those (compact_jacobians, in float64) is asked for them (solver.problem).
        self._compact = None
        if (
            self.linalg == "structured"
            and self.device.type == "cpu"
            and self.ldtype == torch.float64
            and getattr(problem, "compact_jacobians", False)
            and self._sparsity is not None
            and self._prev_columns is not None
        ):
            m = int(problem.num_eq) + int(problem.num_ineq)
            self._compact = self._pattern_for(self._prev_columns, nv, m)
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if generators is None:
            generators = make_generators([self.seed + b for b in range(B)], self.device)
        if len(generators) != B:
            raise ValueError(f"need one generator per problem: got {len(generators)} for B = {B}")
        if x0 is not None:
            x = x0
        else:
            N0 = self.num_particles if num_particles is None else int(num_particles)
            if N0 < 1:
                raise ValueError(f"num_particles must be >= 1, got {N0}")
            x = (initializer or _default_init)(problem, N0, generators)
        if x.dim() != 4 or x.shape[0] != B or x.shape[2] != T or x.shape[3] != nv:
            raise ValueError(
                f"initial particles must have shape (B={B}, N, T={T}, nv={nv}), got {tuple(x.shape)}"
            )
        lo, hi = problem.bounds()
        lo = lo.to(self.device, self.dtype).unsqueeze(1)
        hi = hi.to(self.device, self.dtype).unsqueeze(1)
        x = torch.clamp(x.to(self.device, self.dtype), lo, hi)
        # The structured path's kernels split the particles over threads of their own; torch's
        # operations between them then run on one thread (_torch_on_one_thread).
        self._threads_now = self.threads or torch.get_num_threads()
        one = self.linalg == "structured" and self.linalg_workers(B * x.shape[1]) > 1
        with _torch_on_one_thread(one):
            return self._iterate(
                problem, x, lo, hi, iterations, generators, extra_costs, resample, stop, ws, t_start
            )

    def _iterate(
        self,
        problem: TrajectoryProblem,
        x: Tensor,
        lo: Tensor,
        hi: Tensor,
        iterations: int,
        generators: Sequence[torch.Generator],
        extra_costs: Sequence[ExtraCost],
        resample: bool,
        stop: Callable[[], bool] | None,
        ws: Workspace,
        t_start: float,
    ) -> SolveResult:
        """``solve``'s iterations from the clamped initial particles x (B, N, T, nv)."""
        B, nv, ne = int(problem.batch_size), int(problem.knot_dim), int(problem.num_eq)

        ev = self._evaluate(problem, x, jacobians=resample, extra_costs=extra_costs, ws=ws)
        z = torch.sqrt(2.0 * ev.ineq.abs()).clamp_(max=self.slack_clamp).to(self.dtype)
        if resample:
            xr, zr = self._resample(ev, x.to(self.ldtype), z.to(self.ldtype), generators, ne, ws)
            x, z = xr.to(self.dtype), zr.to(self.dtype)
            x = torch.clamp(x, lo, hi)
            z = z.clamp(-self.slack_clamp, self.slack_clamp)

        hist: dict[str, list[Tensor]] = {
            k: [] for k in ("cost_mean", "cost_min", "violation_max", "violation_mean")
        }
        fallbacks = 0
        anneal = iterations > self.anneal_above
        held: Tensor | None = None  # variables the last step pushed into a bound, (B, N, T, nv)
        for k in range(iterations):
            if stop is not None and stop():
                break
            ev = self._evaluate(problem, x, jacobians=True, extra_costs=extra_costs, ws=ws)
            _record(hist, ev)
            gamma = (k / (iterations - 1)) if anneal else 1.0
            dl, nfb = self._direction(ev, x.to(self.ldtype), z.to(self.ldtype), gamma, ne, ws, held)
            d = dl.to(self.dtype)
            fallbacks += nfb
            x_new = x - self.step_size * d[..., :nv]
            if self.freeze_at_bounds:
                held = (x_new < lo) | (x_new > hi)
                if not bool(held.any()):
                    held = None
            x = torch.clamp(x_new, lo, hi)
            z = (z - self.step_size * d[..., nv:]).clamp_(-self.slack_clamp, self.slack_clamp)

        ev = self._evaluate(problem, x, jacobians=False, extra_costs=extra_costs, ws=ws)
        _record(hist, ev)
        viol = _violation(ev)
        penalties = ev.cost + self.penalty_weight * viol
        best_index = penalties.argmin(dim=1)
        xo = x.to(problem.dtype)
        best = xo[torch.arange(B, device=x.device), best_index]
        total = time.perf_counter() - t_start
        return SolveResult(
            particles=xo,
            slacks=z.to(problem.dtype),
            best=best,
            best_index=best_index,
            penalties=penalties,
            cost=ev.cost,
            violation=viol,
            history={k: torch.stack(v) for k, v in hist.items()},
            fallbacks=fallbacks,
            timing={
                "total": total,
                "evaluate": self._eval_s,
                "solver": total - self._eval_s,
                "extra": self._extra_s,
                "factor": self._factor_s,
            },
        )

    # ------------------------------------------------------------------ internals
    def _evaluate(
        self,
        problem: TrajectoryProblem,
        x: Tensor,
        jacobians: bool,
        extra_costs: Sequence[ExtraCost],
        ws: Workspace,
    ) -> Evaluation:
        """Evaluate the problem (+ extra costs); values and the cost gradient in the linalg dtype,
        the constraint Jacobians in the problem's dtype (the compact ones in the linalg dtype,
        in ws's buffer "jacobian_values")."""
        t0 = time.perf_counter()
        xp = x.to(problem.dtype)
        pattern = self._compact if jacobians else None
        if pattern is not None:
            B, N, T = x.shape[:3]
            buf = ws.get("jacobian_values", (T, B * N, pattern.nnz), x, dtype=torch.float64)
            ev = problem.evaluate_compact(xp, pattern.layout, buf, check=self.check_sparsity)  # type: ignore[attr-defined]
        else:
            ev = problem.evaluate(xp, jacobians=jacobians)
        ld = self.ldtype

        cost = ev.cost.to(ld)
        grad = None if ev.cost_grad is None else ev.cost_grad.to(ld)
        t_extra = time.perf_counter()
        for i, extra in enumerate(extra_costs):
            c_extra, g_extra = extra(xp)
            _check_finite_extra(c_extra, g_extra, i)
            cost = cost + c_extra.to(ld)
            if jacobians:
                grad = g_extra.to(ld) if grad is None else grad + g_extra.to(ld)
        if extra_costs:
            self._extra_s += time.perf_counter() - t_extra
        # The Jacobian blocks stay in the problem's dtype: _jacobian converts them while it copies
        # them into the knot-major blocks (one pass instead of two).
        out = Evaluation(
            cost=cost,
            cost_grad=grad if jacobians else None,
            eq=ev.eq.to(ld),
            eq_jac_prev=ev.eq_jac_prev if jacobians else None,
            eq_jac_cur=ev.eq_jac_cur if jacobians else None,
            ineq=ev.ineq.to(ld),
            ineq_jac_prev=ev.ineq_jac_prev if jacobians else None,
            ineq_jac_cur=ev.ineq_jac_cur if jacobians else None,
            jac_values=ev.jac_values if jacobians else None,
        )
        _check_finite(out, problem, jacobians, pattern)
        if jacobians and pattern is None and self.check_sparsity and self._sparsity is not None:
            assert ev.eq_jac_cur is not None and ev.eq_jac_prev is not None
            assert ev.ineq_jac_cur is not None and ev.ineq_jac_prev is not None
            check_sparsity(
                self._sparsity,
                (ev.eq_jac_cur, ev.eq_jac_prev, ev.ineq_jac_cur, ev.ineq_jac_prev),
                (problem.eq_names, problem.ineq_names),
            )
        self._eval_s += time.perf_counter() - t0
        return out

    def _jacobian(
        self, ev: Evaluation, z: Tensor, ne: int, ws: Workspace, held: Tensor | None = None
    ) -> KnotJacobian | CompactJacobian:
        """Knot-major float64 Jacobian blocks (T, B*N, m, nv) of the evaluation, slacks z (B, N, T, ni);
        the compact form when the evaluation is compact.

        held (B, N, T, nv): variables held at a bound; their Jacobian columns are dropped so
        that the return step uses the free variables instead of being clamped away (in place,
        for a compact evaluation: its values are not read again).
        """
        if ev.jac_values is not None:
            assert self._compact is not None
            B, N, T, ni = z.shape
            zt = z.permute(2, 0, 1, 3).reshape(T, B * N, ni)
            cj = CompactJacobian(ev.jac_values, zt, ne, self._compact.nv, self._compact)
            if held is not None:
                keep = (~held).permute(2, 0, 1, 3).reshape(T, B * N, -1)
                cj.drop_columns(keep, self.linalg_workers(B * N))
            return cj
        assert ev.eq_jac_cur is not None and ev.ineq_jac_cur is not None
        assert ev.eq_jac_prev is not None and ev.ineq_jac_prev is not None
        B, N, T, _, nv = ev.eq_jac_cur.shape
        ni = ev.ineq.shape[-1]
        m = ne + ni
        # Columns of x_{t-1} that the rows of knot t depend on: declared by the problem
        # (optional attribute prev_columns) or detected (exact zeros elsewhere).
        cols = self._prev_columns
        if cols is None and T > 1:
            used = torch.zeros(nv, dtype=torch.long, device=ev.eq_jac_prev.device)
            for blk in (ev.eq_jac_prev, ev.ineq_jac_prev):
                if blk.shape[-2]:
                    used += torch.count_nonzero(blk[:, :, 1:], dim=(0, 1, 2, 3))
            if not bool((used > 0).all()):
                cols = (used > 0).nonzero().squeeze(-1)
        p = nv if cols is None else int(cols.numel())
        # cur and prev side by side in one buffer [cur | prev] (T, B, N, m, nv + p), so that the
        # diagonal Gram blocks are one product (KnotJacobian.joint).
        both = ws.get("jacobian", (T, B, N, m, nv + p), ev.eq, dtype=self.ldtype)
        cur, prev = both[..., :nv], both[..., nv:]
        span = _span(cols)

        def pick(t: Tensor) -> Tensor:
            """t restricted to the columns of x_{t-1} the rows depend on."""
            if cols is None:
                return t
            return t[..., span] if span is not None else t.index_select(-1, cols)

        # Held columns are zeroed in the same pass as the copy (a multiply by 0 or 1 into the
        # buffer): at 32 problems each pass over it is some 60 MB.
        free: tuple[Tensor, Tensor] | None = None  # (T, B, N, 1, nv) and its previous knots' columns
        if held is not None:
            free_cur = (~held).permute(2, 0, 1, 3).unsqueeze(-2).to(self.ldtype)
            free = (free_cur, pick(free_cur[:-1]))
        for rows, blk_cur, blk_prev in (
            (slice(0, ne), ev.eq_jac_cur, ev.eq_jac_prev),
            (slice(ne, m), ev.ineq_jac_cur, ev.ineq_jac_prev),
        ):
            src_cur = blk_cur.permute(2, 0, 1, 3, 4)
            src_prev = pick(blk_prev).permute(2, 0, 1, 3, 4)[1:]
            if free is None:
                cur[..., rows, :].copy_(src_cur)
                prev[1:, ..., rows, :].copy_(src_prev)
            else:
                torch.mul(src_cur, free[0], out=cur[..., rows, :])
                torch.mul(src_prev, free[1], out=prev[1:, ..., rows, :])
        prev[0] = 0.0
        zt = z.permute(2, 0, 1, 3).reshape(T, B * N, ni)
        flat = both.view(T, B * N, m, nv + p)
        return KnotJacobian(cur=flat[..., :nv], prev=flat[..., nv:], z=zt, ne=ne, prev_cols=cols, joint=flat)

    def linalg_workers(self, particles: int) -> int:
        """Threads the block Cholesky and its solves split ``particles`` (B * N) over.

        The split is for the CPU's LAPACK loops: from ``linalg_threads.min_particles`` on,
        ``linalg_threads.count`` threads (0: torch's thread count); on a GPU one batched launch
        is better, so 1 there.
        """
        if self.device.type != "cpu" or particles < self.split_min:
            return 1
        return self.threads or self._threads_now or torch.get_num_threads()

    def _pattern_for(self, cols: Tensor | None, nv: int, m: int) -> Pattern:
        """The structured path's Pattern for the coupled columns cols (declared, or detected per
        iteration when the problem declares none), planned once per set of columns in a solve.
        Read once into a local: a concurrent solve on this solver may replace the cached one."""
        key = None if cols is None else tuple(cols.tolist())
        cached = self._pattern
        if cached is None or cached[0] != key:
            cached = (key, plan_pattern(self._sparsity, cols, nv, m))
            self._pattern = cached
        return cached[1]

    def _factor(
        self, jac: KnotJacobian | CompactJacobian, ws: Workspace
    ) -> tuple[BlockCholesky | StructuredFactor, int]:
        t0 = time.perf_counter()
        workers = self.linalg_workers(jac.particles)
        chol: BlockCholesky | StructuredFactor
        if self.linalg == "structured":
            pattern = (
                jac.pattern
                if isinstance(jac, CompactJacobian)
                else self._pattern_for(jac.prev_cols, jac.nv, jac.rows)
            )
            chol = factor_structured(
                jac, pattern, self.reg, self.fallback_factor, self.fallback_tries, workers, ws
            )
        else:
            assert isinstance(jac, KnotJacobian)
            chol = factor_gram(jac, self.reg, self.fallback_factor, self.fallback_tries, workers, ws)
        self._factor_s += time.perf_counter() - t0
        return chol, int((chol.reg > self.reg).sum())

    def _direction(
        self,
        ev: Evaluation,
        x: Tensor,
        z: Tensor,
        gamma: float,
        ne: int,
        ws: Workspace,
        held: Tensor | None = None,
    ) -> tuple[Tensor, int]:
        """The CSVTO step d (B, N, T, nv + ni) and the number of factorisation fallbacks.

        held (B, N, T, nv): variables held at a bound; their Jacobian columns are dropped so
        that the return step uses the free variables instead of being clamped away.
        """
        assert ev.cost_grad is not None
        B, N, T, nv = x.shape
        ni = z.shape[-1]
        M = B * N
        jac = self._jacobian(ev, z, ne, ws, held)
        chol, nfb = self._factor(jac, ws)
        C = torch.cat([ev.eq, ev.ineq + 0.5 * z.square()], dim=-1)  # (B, N, T, m)

        # The compiled kernels (the structured path's) take the Stein sum from round one's
        # solves directly; the tensor operations below it are the reference (every other path).
        fused = isinstance(chol, StructuredFactor) and chol.compiled
        workers = self.linalg_workers(M)

        # Kernel on the flattened trajectories.
        X = x.reshape(B, N, T * nv)
        if fused:
            sq = x.new_empty(B, N, N)
            Xn, sqn = X.detach().contiguous().numpy(), sq.numpy()
            _run_split(lambda sl: _kernels().sq_dists(Xn, sqn, sl.start, sl.stop), B, workers)
        else:
            diff = X.unsqueeze(2) - X.unsqueeze(1)  # (B, j, i, D)
            sq = diff.square().sum(-1)  # (B, j, i)
        if N > 1:
            iu = torch.triu_indices(N, N, offset=1, device=x.device)
            med = sq[:, iu[0], iu[1]].median(dim=-1).values  # (B,)
            h = med / math.log(N) + self.bandwidth_eps
        else:
            h = torch.ones(B, dtype=x.dtype, device=x.device)
        Kmat = torch.exp(-sq / h[:, None, None])  # (B, j, i), symmetric

        # Round 1: for every particle j, project its columns [x_i - xbar for all i, -grad_j]
        # and solve A_j^{-1} C_j, with one factorisation and one pair of sweeps. Knot-major.
        xc = x - x.mean(dim=1, keepdim=True)  # (B, N, T, nv)
        g = -ev.cost_grad.permute(2, 0, 1, 3).reshape(T, M, nv, 1)
        Cr = C.permute(2, 0, 1, 3).reshape(T, M, -1, 1)
        coef = 2.0 / h
        if fused:
            assert isinstance(chol, StructuredFactor)
            Sx, Sz, xi = stein_compiled(chol, xc, g, Cr, Kmat, coef, gamma, ws, workers)
        else:
            Sx, Sz, xi = stein_reference(jac, chol, xc, g, Cr, Kmat, coef, gamma)

        # Round 2: phi_i = (1/N) P_i S_i; d = -alpha_J phi + alpha_C xi, knot-major (T, M, ny).
        if fused:  # the same in one kernel pass after the solve (StructuredFactor.step)
            assert isinstance(chol, StructuredFactor)
            per_knot = self.clip_per == "knot"
            d = chol.step(Sx, Sz, xi, -self.alpha_J / N, self.alpha_C, self.clip, per_knot, B)
            return d, nfb
        ppx, ppz = project(jac, chol, Sx, Sz)
        d = torch.cat([ppx, ppz], dim=-2)[..., 0].mul_(-self.alpha_J / N).add_(xi, alpha=self.alpha_C)
        d = d.view(T, B, N, nv + ni)
        if self.clip_per == "knot":
            norm = d.norm(dim=-1, keepdim=True)  # (T, B, N, 1)
        else:
            norm = torch.linalg.vector_norm(d, dim=(0, 3), keepdim=True)  # (1, B, N, 1)
        scale = torch.clamp(self.clip / norm.clamp_min(1e-300), max=1.0)
        return (d * scale).permute(1, 2, 0, 3).contiguous(), nfb  # (B, N, T, ny)

    def _resample(
        self,
        ev: Evaluation,
        x: Tensor,
        z: Tensor,
        generators: Sequence[torch.Generator],
        ne: int,
        ws: Workspace,
    ) -> tuple[Tensor, Tensor]:
        """Resample particles by penalty, then add tangent-projected Gaussian noise."""
        B, N, T, nv = x.shape
        ni = z.shape[-1]
        p = ev.cost + self.penalty_weight * _violation(ev)
        pmin = p.min(dim=1, keepdim=True).values
        pmax = p.max(dim=1, keepdim=True).values
        pn = (p - pmin) / (pmax - pmin).clamp_min(1e-12)
        weights = torch.softmax(-pn / self.resample_temperature, dim=1)  # (B, N)
        idx_list, noise_list = [], []
        for b in range(B):  # random draws per problem, so batching does not change them
            gen = generators[b]
            idx_list.append(torch.multinomial(weights[b], N, replacement=True, generator=gen))
            noise_list.append(
                torch.randn(N, T, nv + ni, generator=gen, device=x.device, dtype=x.dtype)
                * self.resample_noise
            )
        idx = torch.stack(idx_list)
        noise = torch.stack(noise_list)
        flat = (idx + N * torch.arange(B, device=idx.device)[:, None]).reshape(-1)  # (B*N,)
        jac = self._jacobian(ev, z, ne, ws).select(flat)
        chol, _ = self._factor(jac, ws)
        nt = noise.permute(2, 0, 1, 3).reshape(T, B * N, nv + ni, 1)
        nx, nz = project(jac, chol, nt[:, :, :nv], nt[:, :, nv:])
        proj = torch.cat([nx, nz], dim=-2).view(T, B, N, nv + ni).permute(1, 2, 0, 3)
        xs = _gather(x, idx) + proj[..., :nv]
        zs = _gather(z, idx) + proj[..., nv:]
        return xs, zs


def stein_reference(
    jac: KnotJacobian | CompactJacobian,
    chol: BlockCholesky | StructuredFactor,
    xc: Tensor,
    g: Tensor,
    Cr: Tensor,
    Kmat: Tensor,
    coef: Tensor,
    gamma: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """Round one of an iteration and the Stein sum, by tensor operations (every path's reference).

    For every particle j (of problem b): P_j (x_i - xbar) for every i, P_j (-grad J_j) and
    xi_j = dC_j^T A_j^{-1} C_j, with one solve; then

        S_i = sum_j k_ji [gamma P_j (-grad J_j) + coef_b P_j (x_i - x_j)].

    xc (B, N, T, nv): x - xbar; g (T, M, nv, 1): -grad J; Cr (T, M, m, 1): C; Kmat (B, j, i);
    coef (B,): 2 / h. Returns S as its x and z parts, (T, M, nv, 1) and (T, M, ni, 1), and xi
    (T, M, nv + ni).
    """
    B, N, T, nv = xc.shape
    M = B * N
    cols_x = xc.permute(2, 0, 3, 1).unsqueeze(2).expand(T, B, N, nv, N).reshape(T, M, nv, N)
    ppx, ppz, gxi, gzi = project_solve(jac, chol, torch.cat([cols_x, g], dim=-1), Cr)
    ny = nv + ppz.shape[-2]
    xi = torch.cat([gxi[..., 0], gzi[..., 0]], dim=-1)
    pg = torch.cat([ppx[..., N], ppz[..., N]], dim=-1).view(T, B, N, ny)  # P_j (-grad J_j)
    px = torch.cat([ppx[..., :N], ppz[..., :N]], dim=-2).view(T, B, N, ny, N)  # P_j (x_i - xbar)
    px_self = torch.diagonal(px, dim1=2, dim2=-1).permute(0, 1, 3, 2)  # P_j (x_j - xbar), (T, B, j, ny)
    kc = Kmat * coef[:, None, None]
    S = torch.einsum("bji,tbjy->tbiy", gamma * Kmat, pg)
    S += torch.einsum("bji,tbjyi->tbiy", kc, px)
    S -= torch.einsum("bji,tbjy->tbiy", kc, px_self)
    S = S.reshape(T, M, ny, 1)
    return S[:, :, :nv], S[:, :, nv:], xi


def stein_compiled(
    chol: StructuredFactor,
    xc: Tensor,
    g: Tensor,
    Cr: Tensor,
    Kmat: Tensor,
    coef: Tensor,
    gamma: float,
    ws: Workspace,
    workers: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """``stein_reference`` on the compiled structured path: the columns x_i - xbar (but the last,
    minus the sum of the others) go into the solve once per problem
    (``StructuredFactor.solve_shared``), and the kernel ``stein_sum`` reads the solves where they
    are and writes S and xi, split over the problems (equal to the reference up to rounding)."""
    B, N, T, nv = xc.shape
    M = B * N
    ne = chol.jac.ne
    shared = xc[:, : N - 1].permute(2, 0, 3, 1)  # (T, B, nv, N - 1)
    sol, jr = chol.solve_shared(shared, g, Cr, ws)  # columns: N - 1 shared, the gradient, C
    zd = chol.zd()[..., 0]  # (T, M, ni)
    ni = zd.shape[-1]
    Sx, Sz, xi = xc.new_empty(T, M, nv, 1), xc.new_empty(T, M, ni, 1), xc.new_empty(T, M, nv + ni)
    args = [t.detach().contiguous().numpy() for t in (sol, jr, zd, Kmat, coef)]
    cr = Cr[..., 0].contiguous().numpy()
    outs = (Sx[..., 0].numpy(), Sz[..., 0].numpy(), xi.numpy())

    def part(sl: slice) -> None:
        _kernels().stein_sum(*args, float(gamma), cr, ne, *outs, sl.start, sl.stop)

    _run_split(part, B, workers)
    return Sx, Sz, xi


_ONE_THREAD = threading.Lock()
_one_thread_state = {"depth": 0, "saved": 0}


@contextmanager
def _torch_on_one_thread(active: bool) -> Iterator[None]:
    """torch's CPU operations on one thread while active (nested and concurrent solves share it).

    torch's OpenMP threads spin for a while after each parallel region before they sleep, and the
    structured path alternates torch operations with its kernels' own threads every millisecond
    or so: on 2 cores the spinning took a core from the kernels at every turn. Measured by
    ``avo bench --only csvto`` at 32 problems on 2 torch threads (``csvto_problem_iter_ms_batched``,
    the session note of 2026-12-25): 5.1, 5.2 and 5.7 ms per problem-iteration with the spinning,
    3.7, 4.1 and 4.1 with this. Making libgomp's waiting passive (OMP_WAIT_POLICY, process-wide)
    gave 4.1 and 4.3, but made the dense path at one problem 2x slower and the value term's share
    of a solve larger. The operations between the kernels are small (the solve's own tensors), so
    one thread costs them little.
    """
    if not active:
        yield
        return
    with _ONE_THREAD:
        if _one_thread_state["depth"] == 0:
            _one_thread_state["saved"] = torch.get_num_threads()
            torch.set_num_threads(1)
        _one_thread_state["depth"] += 1
    try:
        yield
    finally:
        with _ONE_THREAD:
            _one_thread_state["depth"] -= 1
            if _one_thread_state["depth"] == 0:
                torch.set_num_threads(_one_thread_state["saved"])


def _span(cols: Tensor | None) -> slice | None:
    """cols as a slice when they are a contiguous increasing run, else None."""
    if cols is None or cols.numel() == 0:
        return None
    lo, n = int(cols[0]), int(cols.numel())
    if int(cols[-1]) - lo + 1 == n and bool((cols[1:] - cols[:-1] == 1).all()):
        return slice(lo, lo + n)
    return None


def _default_init(problem: TrajectoryProblem, n: int, generators: Sequence[torch.Generator]) -> Tensor:
    return problem.initial_particles(n, generators)


def _gather(t: Tensor, idx: Tensor) -> Tensor:
    B = t.shape[0]
    return t[torch.arange(B, device=t.device)[:, None], idx]


def _violation(ev: Evaluation) -> Tensor:
    """sum |eq| + sum max(ineq, 0) per particle, (B, N)."""
    return ev.eq.abs().flatten(2).sum(-1) + ev.ineq.clamp_min(0).flatten(2).sum(-1)


def _record(hist: dict[str, list[Tensor]], ev: Evaluation) -> None:
    rows = torch.cat([ev.eq.abs().flatten(2), ev.ineq.clamp_min(0).flatten(2)], dim=-1)  # (B, N, R)
    hist["cost_mean"].append(ev.cost.mean(dim=1))
    hist["cost_min"].append(ev.cost.min(dim=1).values)
    if rows.shape[-1] == 0:
        zeros = ev.cost.new_zeros(ev.cost.shape[0])
        hist["violation_max"].append(zeros)
        hist["violation_mean"].append(zeros)
    else:
        hist["violation_max"].append(rows.amax(dim=(1, 2)))
        hist["violation_mean"].append(rows.mean(dim=(1, 2)))


def _all_finite(t: Tensor) -> bool:
    # A sum is non-finite when any entry is (or on overflow, which the exact check then clears).
    if bool(torch.isfinite(t.sum())):
        return True
    return bool(torch.isfinite(t).all())


def _first_bad(t: Tensor) -> list[int]:
    return (~torch.isfinite(t)).nonzero()[0].tolist()


def _check_finite(
    ev: Evaluation, problem: TrajectoryProblem, jacobians: bool, pattern: Pattern | None = None
) -> None:
    hint = "the solve was stopped so that no NaN reaches the plan; check the start state and the model"
    if not _all_finite(ev.cost):
        b, n = _first_bad(ev.cost)
        raise NonFiniteError(f"CSVTO: non-finite cost (problem {b}, particle {n}); {hint}")
    for kind, vals, names in (
        ("equality", ev.eq, problem.eq_names),
        ("inequality", ev.ineq, problem.ineq_names),
    ):
        if not _all_finite(vals):
            b, n, t, r = _first_bad(vals)
            raise NonFiniteError(
                f"CSVTO: non-finite {kind} constraint '{names[r]}' at knot {t} "
                f"(problem {b}, particle {n}, row {r}); {hint}"
            )
    if not jacobians:
        return
    assert ev.cost_grad is not None
    if not _all_finite(ev.cost_grad):
        b, n, t, v = _first_bad(ev.cost_grad)
        raise NonFiniteError(
            f"CSVTO: non-finite cost gradient at knot {t}, variable {v} (problem {b}, particle {n}); {hint}"
        )
    if ev.jac_values is not None:
        assert pattern is not None
        if not _all_finite(ev.jac_values):
            t, j, e = _first_bad(ev.jac_values)
            r, of_prev, v = pattern.entry(e, pattern.nv)
            ne, n = int(problem.num_eq), ev.cost.shape[1]
            if r < ne:
                kind, name, row = "equality", problem.eq_names[r], r
            else:
                kind, name, row = "inequality", problem.ineq_names[r - ne], r - ne
            wrt = "the previous knot" if of_prev else "its own knot"
            raise NonFiniteError(
                f"CSVTO: non-finite Jacobian of {kind} constraint '{name}' at knot {t} with respect to "
                f"{wrt} (variable {v}; problem {j // n}, particle {j % n}, row {row}); {hint}"
            )
        return
    for kind, jac, names, wrt in (
        ("equality", ev.eq_jac_cur, problem.eq_names, "its own knot"),
        ("equality", ev.eq_jac_prev, problem.eq_names, "the previous knot"),
        ("inequality", ev.ineq_jac_cur, problem.ineq_names, "its own knot"),
        ("inequality", ev.ineq_jac_prev, problem.ineq_names, "the previous knot"),
    ):
        assert jac is not None
        if not _all_finite(jac):
            b, n, t, r, v = _first_bad(jac)
            raise NonFiniteError(
                f"CSVTO: non-finite Jacobian of {kind} constraint '{names[r]}' at knot {t} with respect to "
                f"{wrt} (variable {v}; problem {b}, particle {n}, row {r}); {hint}"
            )


def _check_finite_extra(cost: Tensor, grad: Tensor, i: int) -> None:
    if not _all_finite(cost):
        b, n = _first_bad(cost)
        raise NonFiniteError(f"CSVTO: extra cost term {i} is non-finite (problem {b}, particle {n})")
    if not _all_finite(grad):
        b, n, t, v = _first_bad(grad)
        raise NonFiniteError(
            f"CSVTO: gradient of extra cost term {i} is non-finite at knot {t}, variable {v} "
            f"(problem {b}, particle {n})"
        )
