"""solver.evaluation: compiled (avo_core.task.compiled) gives the torch evaluation's rows and
Jacobian blocks, to rounding, in every contact mode and every row family."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from avo_core.config import load_config
from avo_core.task import make_problem, planner_state
from tests.core.test_task_problem import _all_modes_task

TORCH = load_config(None, {"solver": {"evaluation": "torch"}})
COMPILED = load_config(None, {"solver": {"evaluation": "compiled"}})
NOMINAL = torch.tensor(TORCH["scene"]["hand"]["nominal_grasp"], dtype=torch.float64)
ALL_MODES = list(itertools.product((0, 1), repeat=3))
FIELDS = ("cost", "cost_grad", "eq", "ineq", "eq_jac_prev", "eq_jac_cur", "ineq_jac_prev", "ineq_jac_cur")


def _task(max_object_step: float | None, links: bool):
    """One sub-task per contact mode (all 8), horizon 3, every cost term on (tilt_delta is 0 in
    the shipped task)."""
    return _all_modes_task(max_object_step, tilt_delta=0.3, links=links)


def _start(b: int, gen: torch.Generator, spread: float) -> torch.Tensor:
    q = NOMINAL + spread * torch.randn(b, 16, generator=gen, dtype=torch.float64)
    tilt = 0.05 * torch.randn(b, 2, generator=gen, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(b, 1, generator=gen, dtype=torch.float64)
    return planner_state(q, torch.cat([tilt, yaw], -1))


def _particles(problem, n: int, gen: torch.Generator, spread: float) -> torch.Tensor:
    x = problem.initial_particles(n, [torch.Generator().manual_seed(i) for i in range(problem.batch_size)])
    x = x + spread * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    f = slice(problem.layout.forces.start, problem.layout.dim)
    x[..., f] += torch.randn(x[..., f].shape, generator=gen, dtype=x.dtype)
    return x


def _pair(task, name: str, start: torch.Tensor, dtype=torch.float64):
    ref = make_problem(task, name, start, TORCH, dtype=dtype)
    fast = make_problem(task, name, start, COMPILED, dtype=dtype)
    assert not ref.constraints.compiled and fast.constraints.compiled
    return ref, fast


def _compare(ref, fast, x: torch.Tensor, rtol: float, jacobians: bool = True) -> None:
    a, b = ref.evaluate(x, jacobians=jacobians), fast.evaluate(x, jacobians=jacobians)
    for field in FIELDS:
        u, v = getattr(a, field), getattr(b, field)
        if u is None:
            assert v is None, field
            continue
        assert u.shape == v.shape and u.dtype == v.dtype, field
        err = float((u - v).abs().max()) if u.numel() else 0.0
        scale = max(float(u.abs().max()) if u.numel() else 0.0, 1.0)
        assert err <= rtol * scale, f"{field}: max |torch - compiled| = {err:.3g} (scale {scale:.3g})"
        # entries the torch path leaves zero stay zero (the declared sparsity holds for both)
        assert bool(((u == 0) <= (v.abs() <= rtol * scale)).all()), field


@pytest.mark.parametrize("links", [True, False], ids=["links", "no-links"])
@pytest.mark.parametrize("max_object_step", [None, 0.05], ids=["no-step", "step"])
def test_compiled_rows_equal_torch_rows_in_every_mode(max_object_step, links) -> None:
    task = _task(max_object_step, links)
    gen = torch.Generator().manual_seed(7)
    for bits in ALL_MODES:
        name = "m" + "".join(map(str, bits))
        for spread in (0.02, 0.3):  # near the grasp, and far from it (other parts and faces)
            start = _start(2, gen, spread)
            ref, fast = _pair(task, name, start)
            x = _particles(ref, 3, gen, spread)
            _compare(ref, fast, x, 1e-10)
            _compare(ref, fast, x, 1e-10, jacobians=False)


def test_link_clearance_without_finger_pairs() -> None:
    """link_clearance.finger_pairs: [] (the links against the object only): the compiled rows
    build their tables with no pair rows and equal the torch rows."""
    import yaml

    from avo_core.config import CONFIG_DIR
    from avo_core.task import task_from_dict

    data = yaml.safe_load((CONFIG_DIR / "task.yaml").read_text(encoding="utf-8"))
    data["constraints"]["link_clearance"]["finger_pairs"] = []
    task = task_from_dict(data, "no finger pairs")
    gen = torch.Generator().manual_seed(3)
    ref, fast = _pair(task, task.sequence[-1].name, _start(2, gen, 0.02))
    assert ref.num_ineq == fast.num_ineq
    _compare(ref, fast, _particles(ref, 3, gen, 0.02), 1e-10)


def test_the_comparison_reaches_every_branch_of_the_contacts() -> None:
    """The states above put fingertips near every part, inside and outside, and on rims: the
    equality is not only checked where one branch of the distance is taken."""
    task = _task(None, True)
    gen = torch.Generator().manual_seed(7)
    parts, inside, rim = set(), 0, 0
    for spread in (0.02, 0.3):
        start = _start(64, gen, spread)
        ref, _ = _pair(task, "m111", start)
        x = _particles(ref, 3, gen, spread)
        q = ref.hand.full_joints(x[..., :12].reshape(-1, 12))
        tips = ref.hand.fingertip_positions(q)  # (M, 4, 3)
        o = x[..., 12:15].reshape(-1, 1, 3)
        sc = ref.screwdriver.sphere_contact_world(tips, o, ref.hand.tip_radius)
        parts |= set(sc.part.flatten().tolist())
        inside += int((sc.dist < -ref.hand.tip_radius).sum())
        p_obj = ref.screwdriver.world_to_object(tips, o)
        rho = p_obj[..., :2].norm(dim=-1)
        sd = ref.screwdriver
        beside = rho > sd.radius[sc.part]
        beyond = (p_obj[..., 2] - sd.z_mid[sc.part]).abs() > sd.half[sc.part]
        rim += int((beside & beyond).sum())
    assert parts == {0, 1, 2}
    assert inside > 0 and rim > 0


def test_compiled_rows_of_the_shipped_subtasks_at_full_horizon() -> None:
    gen = torch.Generator().manual_seed(3)
    from avo_core.task import task_from_config

    task = task_from_config(TORCH)
    for sub in task.sequence:
        start = _start(2, gen, 0.05)
        ref, fast = _pair(task, sub.name, start)
        _compare(ref, fast, _particles(ref, 4, gen, 0.02), 1e-10)


def test_float32_problems_get_the_compiled_rows_in_float32() -> None:
    task = _task(0.05, True)
    gen = torch.Generator().manual_seed(11)
    start = _start(2, gen, 0.05)
    ref, fast = _pair(task, "m101", start, dtype=torch.float32)
    x = _particles(ref, 3, gen, 0.02)
    _compare(ref, fast, x, 2e-4)  # float32 rounding of the torch path; the compiled one is float64 inside


def test_a_single_knot_and_an_empty_batch() -> None:
    task = _task(None, True)
    gen = torch.Generator().manual_seed(5)
    start = _start(1, gen, 0.05)
    ref = make_problem(task, "m011", start, TORCH, horizon=1)
    fast = make_problem(task, "m011", start, COMPILED, horizon=1)
    _compare(ref, fast, _particles(ref, 1, gen, 0.02), 1e-10)
    empty = torch.zeros(0, fast.layout.dim, dtype=torch.float64)
    kc = fast.constraints.evaluate(
        torch.zeros(0, 15, dtype=torch.float64), empty, torch.zeros(0, dtype=torch.bool)
    )
    assert kc.eq.shape == (0, fast.num_eq) and kc.ineq_jac_cur is not None and kc.ineq_jac_cur.shape[0] == 0


def test_knots_split_over_threads_give_the_same_bits() -> None:
    task = _task(0.05, True)
    gen = torch.Generator().manual_seed(13)
    _, fast = _pair(task, "m101", _start(4, gen, 0.05))
    x = _particles(fast, 5, gen, 0.05).reshape(-1, fast.layout.dim)  # 60 knots
    prev = x[:, :15].roll(1, 0)
    last = torch.arange(x.shape[0]) % 3 == 2
    one = fast.constraints.evaluate(prev, x, last, workers=1)
    for workers in (2, 3, 7):
        split = fast.constraints.evaluate(prev, x, last, workers=workers)
        for field in ("eq", "ineq", "eq_jac_prev", "eq_jac_cur", "ineq_jac_prev", "ineq_jac_cur"):
            assert torch.equal(getattr(one, field), getattr(split, field)), (workers, field)
