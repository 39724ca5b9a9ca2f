"""The structured linear algebra (solver.linalg: structured) against the dense reference path,
and the sparsity declarations it reads (solver.check_sparsity). Both of its kernels (numba,
the CPU's; torch, a GPU's) are held to the dense path on the CPU."""

from __future__ import annotations

import copy
import itertools
import logging
import math

import numpy as np
import pytest
import torch
import yaml

from avo_core.config import CONFIG_DIR, load_config
from avo_core.solver.banded import (
    KnotJacobian,
    Workspace,
    dense_jacobian,
    factor_gram,
    project,
    project_solve,
)
from avo_core.solver.csvto import CSVTO, NonFiniteError, make_generators, stein_compiled, stein_reference
from avo_core.solver.problem import Sparsity
from avo_core.solver.structured import (
    CompactJacobian,
    SparsityError,
    compact_of,
    factor_structured,
    plan_pattern,
)
from avo_core.solver.toys import ChainQP, CircleProblem
from avo_core.task import make_problem, planner_state, task_from_dict

F64 = torch.float64
CFG = load_config()
ALL_MODES = list(itertools.product((0, 1), repeat=3))
NOMINAL = torch.tensor(CFG["scene"]["hand"]["nominal_grasp"], dtype=F64)
RTOL = 1e-8
KERNELS = ("numba", "torch")


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _modes_task():
    """The shipped task (link clearance on) with one sub-task per contact mode, horizon 4."""
    data = yaml.safe_load((CONFIG_DIR / "task.yaml").read_text(encoding="utf-8"))
    data["sequence"] = [
        {"name": "m" + "".join(map(str, b)), "mode": list(b), "horizon": 4, "goal": {"yaw_offset": -0.3}}
        for b in ALL_MODES
    ]
    return task_from_dict(data, "all-modes test task")


TASK = _modes_task()


def _solver(linalg: str, **overrides) -> CSVTO:
    cfg = copy.deepcopy(CFG["solver"])
    cfg.update(linalg=linalg, check_sparsity=True, **overrides)
    return CSVTO(cfg, dtype=F64)


def _problem(bits, b: int = 2, horizon: int = 4, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    q = NOMINAL + 0.05 * torch.randn(b, 16, generator=gen, dtype=F64)
    tilt = 0.03 * torch.randn(b, 2, generator=gen, dtype=F64)
    yaw = 2 * math.pi * torch.rand(b, 1, generator=gen, dtype=F64)
    start = planner_state(q, torch.cat([tilt, yaw], -1))
    return make_problem(TASK, "m" + "".join(map(str, bits)), start, CFG, horizon=horizon)


def _particles(problem, n: int = 3, seed: int = 1) -> torch.Tensor:
    """Default initial particles with every variable perturbed (objects moving, forces on)."""
    gens = make_generators(range(problem.batch_size))
    x = problem.initial_particles(n, gens)
    g = torch.Generator().manual_seed(seed)
    x = x + 0.02 * torch.randn(x.shape, generator=g, dtype=F64)
    f = slice(problem.layout.forces.start, problem.layout.dim)
    x[..., f] += torch.randn(x[..., f].shape, generator=g, dtype=F64)
    lo, hi = problem.bounds()
    return torch.maximum(torch.minimum(x, hi[:, None]), lo[:, None])


def _jacobian(solver: CSVTO, problem, x: torch.Tensor, held: torch.Tensor | None = None) -> KnotJacobian:
    """The knot-major Jacobian the solver builds for particles x (slacks from the values)."""
    solver._prev_columns = torch.tensor(problem.prev_columns)
    solver._sparsity = problem.sparsity
    solver._eval_s = solver._extra_s = 0.0
    solver._compact = None  # the dense blocks (the compact form: test_compact_*)
    ev = solver._evaluate(problem, x, jacobians=True, extra_costs=(), ws=Workspace())
    z = torch.sqrt(2.0 * ev.ineq.abs()).clamp(max=solver.slack_clamp)
    return solver._jacobian(ev, z, problem.num_eq, Workspace(), held)


def _close(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    err = float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))
    assert err <= RTOL, f"{what}: relative difference {err:.2e} > {RTOL:g}"


def _pattern(problem, jac: KnotJacobian):
    return plan_pattern(problem.sparsity, jac.prev_cols, problem.knot_dim, jac.rows)


def _same_products(jac: KnotJacobian, dense, struct, what: str) -> None:
    """solve, both projections and the combined projection and solve of struct equal dense's."""
    g = torch.Generator().manual_seed(2)
    T, M, m, nv = jac.cur.shape
    ni = jac.z.shape[-1]
    r = torch.randn(T, M, m, 5, generator=g, dtype=F64)
    _close(struct.solve(r), dense.solve(r), f"solve, {what}")
    vx = torch.randn(T, M, nv, 3, generator=g, dtype=F64)
    vz = torch.randn(T, M, ni, 3, generator=g, dtype=F64)
    for v in (vz, None):
        for got, want in zip(project(jac, struct, vx, v), project(jac, dense, vx, v), strict=True):
            _close(got, want, f"projection, {what}, vz {'given' if v is not None else 'zero'}")
    for got, want in zip(project_solve(jac, struct, vx, r), project_solve(jac, dense, vx, r), strict=True):
        _close(got, want, f"projection and solve, {what}")


@pytest.mark.parametrize("bits", ALL_MODES, ids=lambda b: "".join(map(str, b)))
def test_structured_solve_and_projection_equal_dense_in_every_mode(bits) -> None:
    problem = _problem(bits)
    s = _solver("structured")
    x = _particles(problem)
    # Some variables held at a bound: their columns are dropped, as after a clamped step.
    held = torch.zeros_like(x, dtype=torch.bool)
    held[:, 0, 1, 15:20] = True
    for h in (None, held):
        jac = _jacobian(s, problem, x, h)
        pattern = _pattern(problem, jac)
        # rows read few of the columns: what the kernels skip
        assert pattern.nnz < 0.3 * jac.rows * (jac.cur.shape[-1] + jac.prev.shape[-1])
        dense = factor_gram(jac, s.reg)
        for kernel in KERNELS:
            struct = factor_structured(jac, pattern, s.reg, kernel=kernel)
            _same_products(jac, dense, struct, f"mode {bits}, {kernel}, held {h is not None}")


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_short_horizons_equal_dense(horizon: int) -> None:
    problem = _problem((1, 1, 1), horizon=horizon)
    s = _solver("structured")
    jac = _jacobian(s, problem, _particles(problem))
    dense = factor_gram(jac, s.reg)
    for kernel in KERNELS:
        struct = factor_structured(jac, _pattern(problem, jac), s.reg, kernel=kernel)
        _same_products(jac, dense, struct, f"T = {horizon}, {kernel}")


def test_undeclared_problems_and_all_coupled_columns_equal_dense() -> None:
    """No declared sparsity (every entry read) and no prev_columns (every column coupled)."""
    g = torch.Generator().manual_seed(3)
    T, M, ne, ni, nv = 4, 3, 3, 5, 6
    cur = torch.randn(T, M, ne + ni, nv, generator=g, dtype=F64)
    prev = torch.randn(T, M, ne + ni, nv, generator=g, dtype=F64)
    prev[0] = 0
    z = torch.randn(T, M, ni, generator=g, dtype=F64)
    cols = torch.tensor([0, 4])
    for jac in (
        KnotJacobian(cur, prev, z, ne),
        KnotJacobian(cur, prev[..., cols].contiguous(), z, ne, prev_cols=cols),
    ):
        dense = factor_gram(jac, 1e-6)
        pattern = plan_pattern(None, jac.prev_cols, nv, ne + ni)
        for kernel in KERNELS:
            _same_products(jac, dense, factor_structured(jac, pattern, 1e-6, kernel=kernel), kernel)


@pytest.mark.parametrize("kernel", KERNELS)
def test_failed_factorisation_falls_back_to_more_regularisation(kernel, caplog) -> None:
    # Two equality rows equal and ~1e8: with D^-1 = 1 / reg their part of K is ~1e22, where the
    # identity vanishes in rounding and a pivot of particle 1 is not positive.
    g = torch.Generator().manual_seed(4)
    T, M, ne, ni, nv = 3, 2, 3, 2, 4
    cur = torch.randn(T, M, ne + ni, nv, generator=g, dtype=F64)
    prev = torch.randn(T, M, ne + ni, nv, generator=g, dtype=F64)
    prev[0] = 0
    for block in (cur, prev):
        block[:, 1, 1] = block[:, 1, 0] * 1e8
        block[:, 1, 2] = block[:, 1, 1]
    jac = KnotJacobian(cur, prev, torch.randn(T, M, ni, generator=g, dtype=F64), ne)
    with caplog.at_level(logging.WARNING, logger="avo_core.solver.structured"):
        fac = factor_structured(jac, plan_pattern(None, None, nv, ne + ni), 1e-6, kernel=kernel)
    assert float(fac.reg[0]) == 1e-6  # the healthy particle kept the nominal regularisation
    assert float(fac.reg[1]) > 1e-6
    assert "retried with regularisation" in caplog.text
    D = dense_jacobian(jac)
    A = D @ D.transpose(-1, -2) + fac.reg[:, None, None] * torch.eye(D.shape[-2], dtype=F64)
    r = torch.randn(T, M, ne + ni, 1, generator=g, dtype=F64)
    w = fac.solve(r).permute(1, 0, 2, 3).reshape(M, -1, 1)
    rp = r.permute(1, 0, 2, 3).reshape(M, -1, 1)
    assert torch.isfinite(w).all()
    # each particle solves its own A (with the regularisation it was factorised with) to rounding:
    # the healthy one to double precision, the one with rows of 1e8 to what they leave of it
    for j, tol in ((0, 1e-12), (1, 1e-7)):
        resid = (A[j] @ w[j] - rp[j]).abs().max()
        scale = A[j].abs().max() * w[j].abs().max() + rp[j].abs().max()
        assert float(resid / scale) < tol, j


def test_a_declaration_of_the_wrong_size_is_refused() -> None:
    problem = _problem((1, 1, 1), b=1)
    m, nv = problem.num_eq + problem.num_ineq, problem.knot_dim
    with pytest.raises(
        ValueError, match=rf"declared sparsity is \({m}, {nv}\), but its Jacobian has {m - 1} rows"
    ):
        plan_pattern(problem.sparsity, torch.tensor(problem.prev_columns), nv, m - 1)


@pytest.mark.parametrize("bits", [(1, 1, 1), (1, 0, 1), (0, 0, 0)], ids=lambda b: "".join(map(str, b)))
def test_structured_steps_and_solve_equal_dense(bits) -> None:
    problem = _problem(bits)
    x0 = _particles(problem, n=4)
    a = _solver("dense").solve(problem, 4, x0=x0, resample=True)
    b = _solver("structured").solve(problem, 4, x0=x0, resample=True)
    for k in ("particles", "slacks"):
        _close(getattr(b, k), getattr(a, k), f"{k} after 4 iterations, mode {bits}")
    assert torch.equal(a.best_index, b.best_index)


def test_structured_batched_solve_equals_single_solves() -> None:
    problem = _problem((1, 1, 1), b=3)
    # min_particles 1: the particles split over two threads
    s = _solver("structured", linalg_threads={"count": 2, "min_particles": 1})
    x0 = _particles(problem, n=3)
    both = s.solve(problem, 3, x0=x0, generators=make_generators([5, 6, 7]))
    for i in range(3):
        one = make_problem(TASK, "m111", problem.start_state[i : i + 1], CFG, horizon=4)
        single = s.solve(one, 3, x0=x0[i : i + 1], generators=make_generators([5 + i]))
        _close(both.particles[i : i + 1], single.particles, f"problem {i}")


@pytest.mark.parametrize("bits", [(1, 1, 1), (0, 1, 0)], ids=lambda b: "".join(map(str, b)))
@pytest.mark.parametrize("workers", [1, 2])
def test_compiled_stein_sum_equals_the_tensor_reference(bits, workers) -> None:
    """Round one and the Stein sum from the compiled kernels (shared columns, ``stein_sum``)
    against the tensor operations, on the same factorisation; problems split over threads."""
    problem = _problem(bits, b=3)
    s = _solver("structured")
    x = _particles(problem, n=4)
    jac = _jacobian(s, problem, x)
    chol = factor_structured(compact_of(jac, _pattern(problem, jac)), _pattern(problem, jac), s.reg)
    assert chol.compiled
    B, N, T, nv = x.shape
    M, m = B * N, jac.rows
    g = torch.Generator().manual_seed(3)
    xc = x - x.mean(dim=1, keepdim=True)
    grad = torch.randn(T, M, nv, 1, generator=g, dtype=F64)
    Cr = torch.randn(T, M, m, 1, generator=g, dtype=F64)
    a = torch.rand(B, N, N, generator=g, dtype=F64)
    Kmat = torch.exp(-(a + a.transpose(1, 2)))  # symmetric and positive, as a kernel matrix is
    coef = torch.rand(B, generator=g, dtype=F64) + 0.5
    want = stein_reference(chol.jac, chol, xc, grad, Cr, Kmat, coef, 0.7)
    got = stein_compiled(chol, xc, grad, Cr, Kmat, coef, 0.7, Workspace(), workers)
    # Rounding only: the compiled path takes the last x_i - xbar column as minus the sum of the
    # others and solves J^T D^-1 r by the per-column sweeps (the others four at a time), and K's
    # conditioning (1 / reg on the equality rows) amplifies it.
    for k, (gv, wv) in enumerate(zip(got, want, strict=True)):
        assert gv.shape == wv.shape
        err = float((gv - wv).abs().max() / wv.abs().max())
        assert err <= 1e-10, f"{('S_x', 'S_z', 'xi')[k]}: relative difference {err:.2e}"


@pytest.mark.parametrize("per", ["particle", "knot"])
@pytest.mark.parametrize("workers", [1, 2])
def test_compiled_step_equals_the_tensor_reference(per, workers) -> None:
    """``StructuredFactor.step`` (the second round's projection and the clipped step in one
    kernel pass) against the same from the torch factor's projection and tensor operations."""
    problem = _problem((1, 1, 1), b=3)
    s = _solver("structured")
    x = _particles(problem, n=4)
    jac = _jacobian(s, problem, x)
    pt = _pattern(problem, jac)
    chol = factor_structured(compact_of(jac, pt), pt, s.reg, workers=workers)
    ref = factor_structured(jac, pt, s.reg, kernel="torch")
    assert chol.compiled and not ref.compiled
    B, N, T, nv = x.shape
    M, ni = B * N, jac.rows - jac.ne
    g = torch.Generator().manual_seed(8)
    Sx = torch.randn(T, M, nv, 1, generator=g, dtype=F64)
    Sz = torch.randn(T, M, ni, 1, generator=g, dtype=F64)
    xi = torch.randn(T, M, nv + ni, generator=g, dtype=F64)
    coef, alpha_c, clip = -0.3, 0.8, 2.0
    got = chol.step(Sx, Sz, xi, coef, alpha_c, clip, per == "knot", B)
    px, pz = ref.project(jac, Sx, Sz)
    d = (coef * torch.cat([px, pz], dim=-2)[..., 0] + alpha_c * xi).view(T, B, N, nv + ni)
    norm = d.norm(dim=-1, keepdim=True) if per == "knot" else d.norm(dim=(0, 3), keepdim=True)
    want = (d * torch.clamp(clip / norm, max=1.0)).permute(1, 2, 0, 3)
    assert got.shape == want.shape == (B, N, T, nv + ni)
    assert bool((got.norm(dim=-1) if per == "knot" else got.norm(dim=(2, 3))).max() <= clip * (1 + 1e-12))
    err = float((got - want).abs().max() / want.abs().max())
    assert err <= 1e-9, f"relative difference {err:.2e}"


@pytest.mark.parametrize("columns", [1, 3, 4, 6, 10])
def test_four_column_solve_equals_the_per_column_solve(columns) -> None:
    """``kernels.ksolve4`` (padded groups of four right-hand sides) against ``kernels.ksolve``,
    both with the rows of J x they return; and ``kernels.ksolve`` with J^T u against the solve of
    b + J^T u (three particles: a group of four with one padded lane)."""
    from avo_core.solver import kernels

    problem = _problem((1, 1, 1))
    s = _solver("structured")
    jac = _jacobian(s, problem, _particles(problem, n=3))
    pt = _pattern(problem, jac)
    chol = factor_structured(compact_of(jac, pt), pt, s.reg)
    assert chol.G is not None and chol.Y is not None and chol.VL is not None
    fixed = (chol.G.numpy(), chol.Y.numpy(), chol.VL.numpy(), pt.ptr, pt.mid, pt.fpos, pt.pos, pt.q)
    T, groups, nv = chol.G.shape[:3]
    M, m, ne = jac.particles, jac.rows, jac.ne
    gen = torch.Generator().manual_seed(4)
    b = torch.randn(T, M, nv, columns, generator=gen, dtype=F64)
    a, c = torch.zeros_like(b), torch.zeros_like(b)
    ja, jc = torch.zeros(T, M, m - ne, columns, dtype=F64), torch.zeros(T, M, m - ne, columns, dtype=F64)
    none = np.empty((T, M, 0, columns))
    kernels.ksolve(*fixed, b.numpy(), 1, a.numpy(), m, none, ne, ja.numpy(), 0, groups)
    kernels.ksolve4(*fixed, b.numpy(), 1, c.numpy(), ne, jc.numpy(), 0, groups)
    err = float((a - c).abs().max() / a.abs().max())
    assert err <= 1e-12, f"{columns} columns: relative difference {err:.2e}"
    err = float((ja - jc).abs().max() / ja.abs().max())
    assert err <= 1e-12, f"{columns} columns, J x: relative difference {err:.2e}"
    assert torch.allclose(ja, chol._jvp(a, ne), rtol=1e-12, atol=1e-12 * float(ja.abs().max()))
    # J^T u inside the solve: the same as adding it to b first.
    u = torch.randn(T, M, m - ne, columns, generator=gen, dtype=F64)
    d = torch.zeros_like(b)
    kernels.ksolve(*fixed, b.numpy(), 1, d.numpy(), ne, u.numpy(), m, none, 0, groups)
    want = chol.ksolve(b + chol._vjp(u, ne))
    err = float((d - want).abs().max() / want.abs().max())
    assert err <= 1e-12, f"{columns} columns, J^T u: relative difference {err:.2e}"


def test_toys_solve_equal_dense() -> None:
    g = torch.Generator().manual_seed(1)
    a = torch.randn(2, 4, 3, generator=g, dtype=F64)

    class Declared(ChainQP):
        prev_columns = (0, 1)

    for problem in (
        ChainQP(a, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64)),
        Declared(a, torch.full((2, 4), 0.2, dtype=F64), torch.zeros(2, 3, dtype=F64)),
        CircleProblem(torch.tensor([[2.0, 1.0], [-1.0, 3.0]], dtype=F64)),
    ):
        want = _solver("dense").solve(problem, 15)
        got = _solver("structured").solve(problem, 15)
        _close(got.particles, want.particles, type(problem).__name__)


def test_declared_sparsity_covers_every_jacobian_entry_in_every_mode() -> None:
    for bits in ALL_MODES:
        problem = _problem(bits, b=1, horizon=3)
        s = _solver("structured")
        _jacobian(s, problem, _particles(problem, n=2))  # check_sparsity on: raises if an entry is missed
        sp = problem.sparsity
        assert sp.cur.shape == (problem.num_eq + problem.num_ineq, problem.knot_dim)
        # rows read few columns: the structure the structured path is for
        assert float(sp.cur.float().mean()) < 0.35, bits


def test_a_missed_entry_names_family_knot_and_column() -> None:
    problem = _problem((1, 1, 1), b=1)
    rolling = problem.eq_names.index("rolling")
    cur = problem.sparsity.cur.clone()
    cur[rolling, 13] = False  # rolling reads the object's pitch
    problem.sparsity = Sparsity(cur=cur, prev=problem.sparsity.prev)
    with pytest.raises(SparsityError, match=r"family 'rolling' \(row \d+\) at knot 0 writes d/d x_t\[13\]"):
        _solver("structured").solve(problem, 1, x0=_particles(problem, n=2))
    prev = problem.sparsity.prev.clone()
    cur[rolling, 13] = True
    jl = problem.ineq_names.index("joint_limits") + problem.num_eq
    prev[jl] = False
    problem.sparsity = Sparsity(cur=cur, prev=prev)
    for linalg in ("dense", "structured"):  # the dense blocks' check, and the compact evaluation's
        with pytest.raises(
            SparsityError, match=r"family 'joint_limits' .* at knot 1 writes d/d x_\{t-1\}\[0\]"
        ):
            _solver(linalg).solve(problem, 1, x0=_particles(problem, n=2))


def _compact(problem, x: torch.Tensor, check: bool = True):
    """problem.evaluate_compact of x in the layout the solver plans, and that Pattern."""
    pattern = plan_pattern(
        problem.sparsity,
        torch.tensor(problem.prev_columns),
        problem.knot_dim,
        problem.num_eq + problem.num_ineq,
    )
    B, N, T = x.shape[:3]
    out = torch.full((T, B * N, pattern.nnz), float("nan"), dtype=F64)
    return problem.evaluate_compact(x, pattern.layout, out, check=check), pattern


@pytest.mark.parametrize("bits", ALL_MODES, ids=lambda b: "".join(map(str, b)))
def test_compact_evaluation_holds_the_dense_blocks_declared_entries(bits) -> None:
    problem = _problem(bits)
    assert problem.compact_jacobians
    x = _particles(problem)
    ev, pattern = _compact(problem, x)
    dense = _jacobian(_solver("structured"), problem, x)
    want = compact_of(dense, pattern)
    assert torch.equal(ev.jac_values, want.values)  # the same bits, knot 0's previous entries 0
    # ...and nothing else: every nonzero of the dense blocks is a declared entry
    assert float(want.values.abs().sum()) == pytest.approx(float(dense.joint.abs().sum()), rel=1e-13)
    ref = problem.evaluate(x)
    for field in ("cost", "cost_grad", "eq", "ineq"):
        assert torch.equal(getattr(ev, field), getattr(ref, field)), field
    assert ev.eq_jac_cur is None and ev.ineq_jac_prev is None
    # a float32 problem's entries are its dense blocks' float32 values
    p32 = make_problem(TASK, problem.subtask.name, problem.start_state.float(), CFG, horizon=4)
    e32, _ = _compact(p32, x.float())
    assert torch.equal(
        e32.jac_values, compact_of(_jacobian(_solver("structured"), p32, x.float()), pattern).values
    )


def test_compact_jacobians_give_the_dense_blocks_solve_bit_for_bit(monkeypatch) -> None:
    """Resampling, held variables and the particles split over two threads, compact or not."""
    problem = _problem((1, 1, 1), b=3)
    s = _solver("structured", linalg_threads={"count": 2, "min_particles": 1}, step_size=1.0)
    x0 = _particles(problem, n=3)
    drops = []
    real = CompactJacobian.drop_columns
    monkeypatch.setattr(CompactJacobian, "drop_columns", lambda self, *a: drops.append(1) or real(self, *a))
    a = s.solve(problem, 5, x0=x0, resample=True)
    assert drops, "no variable was held at a bound: the test does not reach drop_columns"
    problem.compact_jacobians = False
    b = s.solve(problem, 5, x0=x0, resample=True)
    assert torch.equal(a.particles, b.particles) and torch.equal(a.slacks, b.slacks)


def test_a_non_finite_compact_entry_names_family_knot_and_variable(monkeypatch) -> None:
    problem = _problem((1, 1, 1), b=1)
    rolling = problem.eq_names.index("rolling")
    real = problem.evaluate_compact

    def poisoned(x, layout, out, check=False):
        ev = real(x, layout, out, check)
        out[2, 1, int(layout.ptr[rolling]) + 1] = float("nan")  # knot 2, particle 1
        return ev

    monkeypatch.setattr(problem, "evaluate_compact", poisoned)
    with pytest.raises(
        NonFiniteError,
        match=rf"equality constraint 'rolling' at knot 2 with respect to its own knot \(variable \d+; "
        rf"problem 0, particle 1, row {rolling}\)",
    ):
        _solver("structured").solve(problem, 1, x0=_particles(problem, n=2))


def test_compact_evaluation_refuses_a_wrong_buffer_and_the_torch_rows() -> None:
    problem = _problem((1, 1, 1), b=1)
    x = _particles(problem, n=2)
    _, pattern = _compact(problem, x)
    with pytest.raises(
        ValueError, match=r"out must be a contiguous float64 \(8, \d+\) tensor, got torch.float32"
    ):
        problem.evaluate_compact(x, pattern.layout, torch.empty(4, 2, pattern.nnz))
    slow = make_problem(
        TASK, "m111", problem.start_state, load_config(None, {"solver": {"evaluation": "torch"}})
    )
    assert not slow.compact_jacobians
    with pytest.raises(ValueError, match="evaluate_compact needs the compiled rows"):
        slow.evaluate_compact(x, pattern.layout, torch.empty(4, 2, pattern.nnz, dtype=F64))


def test_bad_linalg_setting_is_refused() -> None:
    with pytest.raises(ValueError, match="'solver.linalg' must be 'dense' or 'structured'"):
        _solver("sparse")
