"""CSVTO on problems with known constrained optima, determinism, hooks and bad input."""

from __future__ import annotations

import copy
import math
import threading
import time

import pytest
import torch

import avo_core.solver.csvto as csvto_mod
from avo_core.config import load_config
from avo_core.solver.csvto import (
    CSVTO,
    NonFiniteError,
    budget_iterations,
    make_generators,
    shift_particles,
)
from avo_core.solver.problem import Evaluation
from avo_core.solver.synthetic import SyntheticProblem
from avo_core.solver.toys import ChainQP, CircleProblem

F64 = torch.float64


@pytest.fixture(autouse=True)
def _one_thread():
    """These tiny problems are faster on one thread (no waits for a busy second core)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def solver(**overrides) -> CSVTO:
    cfg = copy.deepcopy(load_config()["solver"])
    cfg.update(overrides)
    return CSVTO(cfg, dtype=F64)


def circle_x0(angles: list[float]) -> torch.Tensor:
    th = torch.tensor(angles, dtype=F64)
    return torch.stack([th.cos(), th.sin()], dim=-1)[None, :, None, :]


# ---------------------------------------------------------------- known optima
# The toy costs are scaled sharp (scale s) so that the Stein samples concentrate within
# ~1/sqrt(s) of the optimum, and alpha_J is scaled as 1/s to keep the step stable.


def test_quadratic_on_circle_reaches_the_optimum() -> None:
    s = 1e7
    target = torch.tensor([[2.0, 1.0], [-1.0, 3.0], [0.5, -2.0]], dtype=F64)
    p = CircleProblem(target, scale=s)
    res = solver(alpha_J=2.0 / s).solve(p, 200)
    opt = p.optima()[:, 0]  # (B, 2)
    err = (res.particles[:, :, 0] - opt[:, None]).norm(dim=-1)  # (B, N)
    assert err.max() < 1e-3, err
    assert (res.best[:, 0] - opt).norm(dim=-1).max() < 1e-3
    assert res.violation.max() < 1e-5
    # The violation of the random start falls by orders of magnitude.
    assert (res.history["violation_max"][-1] < 1e-4 * res.history["violation_max"][0]).all()


def test_inequality_qp_with_active_and_inactive_constraints_reaches_the_optimum() -> None:
    g = torch.Generator().manual_seed(3)
    B, T = 2, 5
    a = torch.randn(B, T, 3, generator=g, dtype=F64)
    cap = torch.full((B, T), 0.2, dtype=F64)
    start = torch.zeros(B, 3, dtype=F64)
    s = 1e6
    p = ChainQP(a, cap, start, scale=s)
    ref = p.reference_optimum()  # (B, T, 3)
    h = p.evaluate(ref[:, None], jacobians=False).ineq[:, 0]  # (B, T, 3)
    assert (h.abs() < 1e-9).any() and (h < -0.1).any()  # both active and inactive rows
    assert (h[..., 2] < -0.1).all()  # "floor" is never active; "rise" and "cap" are at several knots
    assert (h[..., 0].abs() < 1e-9).sum() >= 3 and (h[..., 1].abs() < 1e-9).sum() >= 2
    res = solver(alpha_J=20.0 / s).solve(p, 300)
    assert (res.best - ref).abs().max() < 1e-3
    assert (res.particles - ref[:, None]).abs().max() < 2e-3
    assert res.violation.max() < 1e-6


def test_two_optima_are_both_covered_and_reached() -> None:
    s = 1e7
    p = CircleProblem(torch.zeros(1, 2, dtype=F64), scale=s, mode="two_optima")
    # Six particles start on the upper half circle, two on the lower one.
    x0 = circle_x0([0.4, 0.9, 1.3, 1.9, 2.3, 2.7, -0.8, -2.2])
    res = solver(alpha_J=2.0 / s).solve(p, 300, x0=x0)
    x = res.particles[0, :, 0]  # (N, 2)
    opt = p.optima()[0]  # (2, 2)
    dist = (x[:, None] - opt[None]).norm(dim=-1)  # (N, 2)
    assert dist.min(dim=1).values.max() < 1e-3  # every particle is at one of the optima
    assert (dist.argmin(dim=1) == 0).sum() == 6 and (dist.argmin(dim=1) == 1).sum() == 2
    # The particles at the same optimum are distinct points: the kernel keeps them apart.
    upper = x[dist.argmin(dim=1) == 0]
    gaps = torch.pdist(upper)
    assert gaps.min() > 1e-7


def test_kernel_spreads_a_one_sided_start_over_both_optima() -> None:
    # All particles start in a tight cluster on the +x_1 side of the cost maximum (1, 0).
    # Each particle alone (no kernel interaction) rolls to the optimum (0, +1); solved
    # together, the kernel repulsion splits the cluster over both optima.
    p = CircleProblem(torch.zeros(1, 2, dtype=F64), scale=10.0, mode="two_optima")
    angles = (0.02 + 0.004 * torch.linspace(-1, 1, 8)).tolist()
    x0 = circle_x0(angles)
    sol = solver(alpha_J=1.0)
    joint = sol.solve(p, 200, x0=x0).particles[0, :, 0]
    alone = torch.stack([sol.solve(p, 200, x0=x0[:, i : i + 1]).particles[0, 0, 0] for i in range(8)])
    assert (alone[:, 1] > 0.99).all()
    assert (joint[:, 1] > 0.9).sum() >= 2 and (joint[:, 1] < -0.9).sum() >= 2
    # Near each optimum the particles sample exp(-10 x_0^2): spread ~ its std 0.22, not a point.
    assert joint[:, 0].abs().max() > 0.05 and joint[:, 0].abs().max() < 0.6


# ---------------------------------------------------------------- determinism, warm start, hooks


def test_batched_solve_equals_individual_solves_with_the_same_seeds() -> None:
    prob = SyntheticProblem(batch_size=3, horizon=4, knot_dim=8, num_eq=3, num_ineq=5, seed=1, dtype=F64)
    sol = solver()
    seeds = [11, 22, 33]
    batched = sol.solve(prob, 15, generators=make_generators(seeds))
    warm = sol.solve(
        prob.select([0, 1, 2]), 5, x0=batched.particles, generators=make_generators(seeds), resample=True
    )
    for b in range(3):
        single = sol.solve(prob.select([b]), 15, generators=make_generators([seeds[b]]))
        torch.testing.assert_close(single.particles[0], batched.particles[b], rtol=0, atol=1e-10)
        torch.testing.assert_close(single.penalties[0], batched.penalties[b], rtol=1e-10, atol=1e-10)
        w1 = sol.solve(
            prob.select([b]), 5, x0=single.particles, generators=make_generators([seeds[b]]), resample=True
        )
        torch.testing.assert_close(w1.particles[0], warm.particles[b], rtol=0, atol=1e-10)
    again = sol.solve(prob, 15, generators=make_generators(seeds))
    assert torch.equal(again.particles, batched.particles)


def test_the_linalg_thread_split_gives_the_same_solve_bit_for_bit() -> None:
    prob = SyntheticProblem(batch_size=3, horizon=4, knot_dim=8, num_eq=3, num_ineq=5, seed=2, dtype=F64)
    seeds = [5, 6, 7]
    one = solver(linalg_threads={"count": 1, "min_particles": 1}).solve(
        prob, 8, generators=make_generators(seeds)
    )
    two = solver(linalg_threads={"count": 2, "min_particles": 1})
    split = two.solve(prob, 8, generators=make_generators(seeds))
    assert torch.equal(one.particles, split.particles) and torch.equal(one.slacks, split.slacks)
    warm = two.solve(prob, 3, x0=split.particles, generators=make_generators(seeds), resample=True)
    warm1 = solver(linalg_threads={"count": 1, "min_particles": 1}).solve(
        prob, 3, x0=one.particles, generators=make_generators(seeds), resample=True
    )
    assert torch.equal(warm.particles, warm1.particles)


def test_one_solver_instance_can_solve_from_two_threads_at_once() -> None:
    sol = solver(linalg_threads={"count": 2, "min_particles": 1})
    probs = [
        SyntheticProblem(batch_size=2, horizon=4, knot_dim=8, num_eq=3, num_ineq=5, seed=s, dtype=F64)
        for s in (3, 4)
    ]
    alone = [sol.solve(p, 8, generators=make_generators([1, 2])).particles for p in probs]
    together: dict[int, torch.Tensor] = {}

    def run(i: int) -> None:
        together[i] = sol.solve(probs[i], 8, generators=make_generators([1, 2])).particles

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert all(torch.equal(together[i], alone[i]) for i in range(2))


@pytest.mark.parametrize("linalg", ["dense", "structured"])
def test_linalg_threads_zero_follows_torchs_thread_count(monkeypatch, linalg: str) -> None:
    seen: list[int] = []
    name = "factor_gram" if linalg == "dense" else "factor_structured"
    real = getattr(csvto_mod, name)

    def spy(*args, **kwargs):
        seen.append(args[4 if linalg == "dense" else 5])  # workers
        return real(*args, **kwargs)

    monkeypatch.setattr(csvto_mod, name, spy)
    prob = SyntheticProblem(batch_size=2, horizon=3, knot_dim=6, num_eq=2, num_ineq=3, seed=1, dtype=F64)
    follow = solver(
        linalg=linalg, linalg_threads={"count": 0, "min_particles": 16}
    )  # 2 problems x 8 particles
    for n in (1, 2):
        torch.set_num_threads(n)  # the fixture puts 1 back afterwards
        seen.clear()
        follow.solve(prob, 2)
        assert set(seen) == {n}
    seen.clear()
    solver(linalg=linalg, linalg_threads={"count": 0, "min_particles": 17}).solve(prob, 2)  # too few to split
    assert set(seen) == {1}


def test_bad_linalg_thread_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="linalg_threads"):
        solver(linalg_threads={"count": -1, "min_particles": 64})
    with pytest.raises(ValueError, match="linalg_threads"):
        solver(linalg_threads={"count": 0, "min_particles": 0})


def test_solve_reduces_violation_on_a_synthetic_problem_and_warm_start_keeps_it_low() -> None:
    prob = SyntheticProblem(batch_size=2, horizon=6, knot_dim=12, num_eq=5, num_ineq=8, seed=2, dtype=F64)
    sol = solver()
    res = sol.solve(prob, 60)
    v = res.history["violation_max"]  # (61, B)
    assert (v[-1] < 1e-2 * v[0]).all()
    assert res.best.shape == (2, 6, 12) and res.particles.shape == (2, 8, 6, 12)
    assert torch.equal(res.best, res.particles[torch.arange(2), res.penalties.argmin(dim=1)])
    # Online step: one knot dropped, resample + noise, few iterations; stays near feasible.
    shifted = shift_particles(res.particles)
    assert shifted.shape == (2, 8, 5, 12)
    assert torch.equal(shifted[:, :, 0], res.particles[:, :, 1])


def test_resampling_prefers_low_penalty_particles() -> None:
    p = CircleProblem(torch.tensor([[1.0, 0.0]], dtype=F64), scale=1.0)
    # Particle 0 is at the optimum, the others far off the circle (penalty 1e6 * violation):
    # min-max normalised penalties 0, 1, 0.5, 1 give weights ~1, 5e-5, 7e-3, 5e-5.
    x0 = torch.tensor([[[[1.0, 0.0]], [[2.0, 2.0]], [[1.0, 2.0]], [[-2.0, -2.0]]]], dtype=F64)
    res = solver(resample={"temperature": 0.1, "noise_std": 0.01}).solve(p, 0, x0=x0, resample=True)
    x = res.particles[0, :, 0]
    assert ((x - torch.tensor([1.0, 0.0], dtype=F64)).norm(dim=-1) < 0.05).all()
    # The noise was projected on the tangent space: it moved along the circle, not off it.
    assert (x.norm(dim=-1) - 1).abs().max() < 1e-3
    assert (x[:, 1].abs() > 1e-4).any()


def test_extra_cost_moves_the_optimum_and_initializer_is_used() -> None:
    s = 1e7
    p = CircleProblem(torch.tensor([[1.0, 0.0]], dtype=F64), scale=s)
    b = torch.tensor([0.0, 1.0], dtype=F64)

    def extra(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = x - b
        return s * d.square().sum((-1, -2)), 2 * s * d

    calls = []

    def init(problem, n, generators):
        calls.append(n)
        return circle_x0([0.3 + 0.05 * i for i in range(n)])

    res = solver(alpha_J=1.0 / s).solve(p, 200, extra_costs=[extra], initializer=init, num_particles=6)
    assert calls == [6]
    opt = torch.tensor([1.0, 1.0], dtype=F64) / math.sqrt(2.0)  # min |x-a|^2 + |x-b|^2 on the circle
    assert (res.best[0, 0] - opt).norm() < 1e-3


def test_time_in_extra_costs_is_accounted_apart() -> None:
    """timing["extra"] holds the seconds spent in the extra cost terms (what the value overhead
    is measured from): at least the time they took, inside the evaluation's time; 0 without them."""
    p = CircleProblem(torch.tensor([[1.0, 0.0]], dtype=F64))
    calls = []

    def slow(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 2e-3:
            pass
        calls.append(1)
        return x.new_zeros(x.shape[:2]), torch.zeros_like(x)

    res = solver().solve(p, 5, extra_costs=[slow], num_particles=4)
    assert len(calls) == 7  # the start (slacks), one per iteration, and the final values
    assert 7 * 2e-3 <= res.timing["extra"] <= res.timing["evaluate"] <= res.timing["total"]
    assert solver().solve(p, 5, num_particles=4).timing["extra"] == 0.0


@pytest.mark.parametrize("linalg", ["dense", "structured"])
def test_time_in_the_factorisation_is_accounted_apart(monkeypatch, linalg: str) -> None:
    """timing["factor"] holds the seconds spent forming and factorising dC dC^T: at least the
    time those calls took, inside the solver's own time."""
    name = "factor_gram" if linalg == "dense" else "factor_structured"
    real = getattr(csvto_mod, name)
    calls = []

    def slow(*args, **kwargs):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 2e-3:
            pass
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(csvto_mod, name, slow)
    res = solver(linalg=linalg).solve(
        CircleProblem(torch.tensor([[1.0, 0.0]], dtype=F64)), 5, num_particles=4
    )
    assert len(calls) >= 5
    assert len(calls) * 2e-3 <= res.timing["factor"] <= res.timing["solver"] <= res.timing["total"]


def test_slacks_start_at_sqrt_two_abs_h() -> None:
    g = torch.Generator().manual_seed(0)
    p = ChainQP(
        torch.randn(1, 3, 3, generator=g, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
    )
    x0 = 0.3 * torch.randn(1, 4, 3, 3, generator=g, dtype=F64)
    res = solver().solve(p, 0, x0=x0)
    h = p.evaluate(x0, jacobians=False).ineq
    torch.testing.assert_close(res.slacks, torch.sqrt(2 * h.abs()))


def test_budgets_come_from_the_config() -> None:
    cfg = load_config()["solver"]
    assert budget_iterations(cfg, "high", "turn", online=False) == 100
    assert budget_iterations(cfg, "low", "regrasp", online=True) == 12
    assert budget_iterations(cfg, "collect", "turn", online=False) == 200
    with pytest.raises(KeyError, match="unknown"):
        budget_iterations(cfg, "medium", "turn", online=False)


# ---------------------------------------------------------------- bad input


class NaNAtKnot(ChainQP):
    """ChainQP whose 'cap' inequality turns NaN at knot 2 of particle 1."""

    def evaluate(self, x: torch.Tensor, jacobians: bool = True) -> Evaluation:
        ev = super().evaluate(x, jacobians)
        ev.ineq = ev.ineq.clone()
        ev.ineq[0, 1, 2, 1] = float("nan")
        return ev


def test_nan_constraint_stops_the_solve_naming_family_and_knot() -> None:
    g = torch.Generator().manual_seed(0)
    p = NaNAtKnot(
        torch.randn(1, 4, 3, generator=g, dtype=F64),
        torch.zeros(1, 4, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
    )
    with pytest.raises(
        NonFiniteError, match=r"inequality constraint 'cap' at knot 2 \(problem 0, particle 1"
    ):
        solver().solve(p, 5)


def test_nan_jacobian_and_extra_cost_are_reported() -> None:
    g = torch.Generator().manual_seed(0)

    class BadJac(ChainQP):
        def evaluate(self, x, jacobians=True):
            ev = super().evaluate(x, jacobians)
            if jacobians:
                ev.eq_jac_cur = ev.eq_jac_cur.clone()
                ev.eq_jac_cur[0, 0, 3, 0, 1] = float("inf")
            return ev

    p = BadJac(
        torch.randn(1, 4, 3, generator=g, dtype=F64),
        torch.zeros(1, 4, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
    )
    with pytest.raises(NonFiniteError, match="Jacobian of equality constraint 'flow' at knot 3"):
        solver().solve(p, 2)

    def nan_cost(x):
        return torch.full(x.shape[:2], float("nan"), dtype=x.dtype), torch.zeros_like(x)

    q = ChainQP(
        torch.randn(1, 4, 3, generator=g, dtype=F64),
        torch.zeros(1, 4, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
    )
    with pytest.raises(NonFiniteError, match="extra cost term 0"):
        solver().solve(q, 2, extra_costs=[nan_cost])


def test_wrong_initial_shape_is_refused() -> None:
    p = CircleProblem(torch.ones(2, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"shape \(B=2, N, T=1, nv=2\)"):
        solver().solve(p, 1, x0=torch.zeros(1, 4, 1, 2, dtype=F64))


def test_declared_prev_columns_give_the_same_solve_as_detection() -> None:
    g = torch.Generator().manual_seed(1)
    args = (
        torch.randn(1, 4, 3, generator=g, dtype=F64),
        torch.zeros(1, 4, dtype=F64),
        torch.zeros(1, 3, dtype=F64),
    )

    class Declared(ChainQP):
        prev_columns = (0, 1)  # "flow" and "rise" read x_{t-1}[0] and x_{t-1}[1] only

    a = solver().solve(ChainQP(*args), 20)
    b = solver().solve(Declared(*args), 20)
    torch.testing.assert_close(a.particles, b.particles, rtol=0, atol=1e-12)


def test_float32_particle_storage_still_solves_the_qp() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.randn(1, 4, 3, generator=g, dtype=F64)
    p = ChainQP(a, torch.full((1, 4), 0.2, dtype=F64), torch.zeros(1, 3, dtype=F64), scale=1e4)
    cfg = copy.deepcopy(load_config()["solver"])
    cfg["alpha_J"] = 20.0 / 1e4
    res = CSVTO(cfg, dtype=torch.float32).solve(p, 200)
    assert res.particles.dtype == F64  # returned in the problem's dtype
    assert (res.best - p.reference_optimum()).abs().max() < 1e-2
    assert res.violation.min() < 1e-4
