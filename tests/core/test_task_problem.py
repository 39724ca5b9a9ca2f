"""The per-mode trajectory problem: analytic Jacobians against finite differences, layout,
initialisation, bounds, state helpers and bad input."""

from __future__ import annotations

import copy
import itertools
import math
from typing import Any

import pytest
import torch
import yaml

from avo_core.config import CONFIG_DIR, load_config
from avo_core.solver.problem import TrajectoryProblem
from avo_core.task import (
    ContactTrajectoryProblem,
    full_joints,
    make_problem,
    planned_joints,
    planner_state,
    split_state,
    task_from_config,
    task_from_dict,
)

CFG = load_config()
TASK = task_from_config(CFG)
NOMINAL = torch.tensor(CFG["scene"]["hand"]["nominal_grasp"], dtype=torch.float64)
RING = CFG["scene"]["hand"]["ring_hold"]
ALL_MODES = list(itertools.product((0, 1), repeat=3))


def _all_modes_task(max_object_step: float | None = None, tilt_delta: float = 0.0, links: bool = True):
    """The shipped task with one sub-task per contact mode (all 8), horizon 3."""
    data = yaml.safe_load((CONFIG_DIR / "task.yaml").read_text(encoding="utf-8"))
    data["constraints"]["max_object_step"] = max_object_step
    data["constraints"]["link_clearance"]["enabled"] = links
    data["costs"]["tilt_delta"] = tilt_delta
    data["sequence"] = [
        {
            "name": "m" + "".join(map(str, bits)),
            "mode": list(bits),
            "horizon": 3,
            "goal": {"yaw_offset": -0.3},
        }
        for bits in ALL_MODES
    ]
    return task_from_dict(data, "all-modes test task")


MODES_TASK = _all_modes_task()


def _start(b: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q = NOMINAL + 0.05 * torch.randn(b, 16, generator=gen, dtype=torch.float64)
    tilt = 0.03 * torch.randn(b, 2, generator=gen, dtype=torch.float64)
    yaw = 2 * math.pi * torch.rand(b, 1, generator=gen, dtype=torch.float64)
    return planner_state(q, torch.cat([tilt, yaw], -1)).to(dtype)


def _random_particles(problem: ContactTrajectoryProblem, n: int, gen: torch.Generator) -> torch.Tensor:
    """Default initial particles, then every variable perturbed (objects moving, forces on)."""
    x = problem.initial_particles(n, [torch.Generator().manual_seed(i) for i in range(problem.batch_size)])
    x = x + 0.02 * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    f = slice(problem.layout.forces.start, problem.layout.dim)
    x[..., f] += torch.randn(x[..., f].shape, generator=gen, dtype=x.dtype)
    return x


def _fd_check(problem: ContactTrajectoryProblem, x: torch.Tensor, eps: float = 1e-6) -> dict[str, float]:
    """Relative error (max |analytic - FD| / max |FD|) of each constraint family and the cost.

    Central differences, perturbing one variable of every other knot at once: rows of knot t
    depend on knots t-1 and t only, so each row sees exactly one perturbed knot. The cost couples
    all knots, so its differences perturb one variable of one knot. Every perturbed copy is a
    particle of one batched evaluation (rows and costs are per particle).
    """
    ev = problem.evaluate(x)
    b, n, t, nv = x.shape
    knots = torch.arange(t)

    def central(steps: torch.Tensor) -> tuple[Any, Any]:
        """steps (M, T, nv) -> evaluations of x + steps and x - steps, particles (B, N * M)."""
        m = steps.shape[0]
        xs = x[:, :, None].expand(b, n, m, t, nv)
        plus = (xs + steps).reshape(b, n * m, t, nv)
        minus = (xs - steps).reshape(b, n * m, t, nv)
        return problem.evaluate(plus, jacobians=False), problem.evaluate(minus, jacobians=False)

    # constraints: one perturbation per (parity, variable)
    steps = torch.zeros(2, nv, t, nv, dtype=x.dtype)
    for parity in (0, 1):
        for v in range(nv):
            steps[parity, v, knots % 2 == parity, v] = eps
    ep, em = central(steps.reshape(2 * nv, t, nv))
    blocks = {"eq": (ev.eq_jac_prev, ev.eq_jac_cur), "ineq": (ev.ineq_jac_prev, ev.ineq_jac_cur)}
    names = {"eq": problem.eq_names, "ineq": problem.ineq_names}
    out: dict[str, float] = {}
    for kind in ("eq", "ineq"):
        rows_all = getattr(ep, kind).shape[-1]
        fd = (getattr(ep, kind) - getattr(em, kind)).reshape(b, n, 2, nv, t, rows_all) / (2 * eps)
        jp, jc = blocks[kind]  # (B, N, T, rows, nv)
        ana = torch.empty_like(fd)
        for parity in (0, 1):
            cur = knots % 2 == parity
            # a row of a perturbed knot sees d/d cur; the next knot's row sees d/d prev
            ana[:, :, parity][:, :, :, cur] = jc[:, :, cur].permute(0, 1, 4, 2, 3)
            ana[:, :, parity][:, :, :, ~cur] = jp[:, :, ~cur].permute(0, 1, 4, 2, 3)
        for fam in dict.fromkeys(names[kind]):
            rows = [i for i, nm in enumerate(names[kind]) if nm == fam]
            err = float((ana[..., rows] - fd[..., rows]).abs().max())
            out[fam] = err / max(float(fd[..., rows].abs().max()), 1e-12)
    # cost: one perturbation per (knot, variable)
    single = torch.zeros(t, nv, t, nv, dtype=x.dtype)
    for k in range(t):
        for v in range(nv):
            single[k, v, k, v] = eps
    cp, cm = central(single.reshape(t * nv, t, nv))
    grad_fd = ((cp.cost - cm.cost) / (2 * eps)).reshape(b, n, t, nv)
    out["cost"] = float((ev.cost_grad - grad_fd).abs().max() / grad_fd.abs().max())
    return out


@pytest.mark.parametrize("bits", ALL_MODES, ids=lambda b: "".join(map(str, b)))
def test_jacobians_match_finite_differences_every_mode(bits) -> None:
    gen = torch.Generator().manual_seed(sum(v << i for i, v in enumerate(bits)))
    start = _start(2, gen)
    problem = make_problem(MODES_TASK, "m" + "".join(map(str, bits)), start, CFG)
    x = _random_particles(problem, 2, gen)
    rel = _fd_check(problem, x)
    expected = {"contact", "rolling", "torque_balance", "joint_balance", "friction", "min_force"}
    if not any(bits):
        expected = {"free_motion", "recontact", "avoid_contact", "object_still"}
    expected |= {"link_clearance", "finger_clearance"}  # in every mode
    assert expected <= set(rel), rel
    bad = {k: v for k, v in rel.items() if not v <= 1e-5}
    assert not bad, f"mode {bits}: relative Jacobian errors above 1e-5: {bad}"


def test_object_step_trust_region_rows() -> None:
    """max_object_step adds one row per knot, |o_t - o_{t-1}|^2 - max^2, in every mode with a contact."""
    task = _all_modes_task(max_object_step=0.05)
    gen = torch.Generator().manual_seed(3)
    for bits in ALL_MODES:
        name = "m" + "".join(map(str, bits))
        problem = make_problem(task, name, _start(2, gen), CFG)
        plain = make_problem(MODES_TASK, name, problem.start_state, CFG)
        if not any(bits):  # the object is held still there: no trust region rows
            assert "object_step" not in problem.ineq_names and problem.num_ineq == plain.num_ineq
            continue
        links = plain.ineq_names.index("link_clearance")  # the link rows come last
        assert problem.ineq_names == (*plain.ineq_names[:links], "object_step", *plain.ineq_names[links:])
        x = _random_particles(problem, 2, gen)
        row = problem.ineq_names.index("object_step")
        o = x[..., problem.layout.o]
        o_prev = torch.cat([problem.start_state[:, None, None, 12:15].expand(2, 2, 1, 3), o[:, :, :-1]], 2)
        expected = (o - o_prev).square().sum(-1) - 0.05**2
        torch.testing.assert_close(problem.evaluate(x, jacobians=False).ineq[..., row], expected)
        # the perturbed particles turn the object by ~0.02-0.1 rad per knot: some rows violated, some not
        assert bool((expected > 0).any()) and bool((expected < 0).any())
        rel = _fd_check(problem, x)
        assert rel["object_step"] <= 1e-5, rel


def test_tilt_delta_cost_term() -> None:
    """costs.tilt_delta adds w sum_t (droll_t^2 + dpitch_t^2) (knot 0 against the start), gradient exact."""
    task = _all_modes_task(tilt_delta=7.0)
    gen = torch.Generator().manual_seed(5)
    problem = make_problem(task, "m111", _start(2, gen), CFG)
    plain = make_problem(MODES_TASK, "m111", problem.start_state, CFG)
    x = _random_particles(problem, 2, gen)
    tilt = x[..., 12:14]
    prev = torch.cat([problem.start_state[:, None, None, 12:14].expand(2, 2, 1, 2), tilt[:, :, :-1]], 2)
    expected = task.costs.scale * 7.0 * (tilt - prev).square().sum((-1, -2))
    extra = problem.evaluate(x, jacobians=False).cost - plain.evaluate(x, jacobians=False).cost
    torch.testing.assert_close(extra, expected)
    assert bool((expected > 0).all())
    assert _fd_check(problem, x)["cost"] <= 1e-5


@pytest.mark.parametrize("name", ["pregrasp", "regrasp", "turn"])
def test_shipped_subtasks_finite_differences(name: str) -> None:
    gen = torch.Generator().manual_seed(7)
    problem = make_problem(TASK, name, _start(1, gen), CFG, horizon=4)
    rel = _fd_check(problem, _random_particles(problem, 2, gen))
    assert max(rel.values()) <= 1e-5, rel


def test_row_families_per_mode() -> None:
    start = _start(1, torch.Generator().manual_seed(0))
    turn = make_problem(TASK, "turn", start, CFG)
    for attr in [*TrajectoryProblem.__annotations__, "evaluate", "bounds", "initial_particles"]:
        assert hasattr(turn, attr), attr
    count = {n: turn.eq_names.count(n) for n in dict.fromkeys(turn.eq_names)}
    assert count == {
        "contact": 3,
        "rolling": 6,
        "force_balance": 3,
        "torque_balance": 3,
        "cap_spin": 1,
        "joint_balance": 12,
    }
    k = TASK.constraints.pyramid_sides
    icount = {n: turn.ineq_names.count(n) for n in dict.fromkeys(turn.ineq_names)}
    assert icount == {
        "friction": 3 * k,
        "min_force": 3,
        "pivot_cone": k,
        "index_region": 1,
        "joint_limits": 12,
        # the trust region's row, when the shipped config sets one
        **({"object_step": 1} if TASK.constraints.max_object_step is not None else {}),
        # link_clearance: 3 samples on each of 3 fingers; finger_clearance: (3 samples + the
        # tips) for each of the 2 finger pairs
        "link_clearance": 9,
        "finger_clearance": 8,
    }
    assert turn.knot_dim == 15 + 12 + 9 + 3
    regrasp = make_problem(TASK, "regrasp", start, CFG)
    assert regrasp.knot_dim == 15 + 12 + 3 + 3
    assert regrasp.eq_names.count("free_motion") == 8 and regrasp.eq_names.count("recontact") == 2
    assert "cap_spin" not in regrasp.eq_names  # implied by the axial torque balance there
    assert regrasp.ineq_names.count("avoid_contact") == 2
    pre = make_problem(TASK, "pregrasp", start, CFG)
    assert pre.horizon == 4 and pre.knot_dim == 27 and "torque_balance" not in pre.eq_names
    for p in (turn, regrasp, pre):
        assert len(p.eq_names) == p.num_eq and len(p.ineq_names) == p.num_ineq


def test_nominal_grasp_is_in_contact_and_balanced_at_rest() -> None:
    """The checked nominal grasp touches the screwdriver with all three tips, the index on the cap."""
    start = planner_state(NOMINAL[None], torch.zeros(1, 3, dtype=torch.float64))
    problem = make_problem(TASK, "turn", start, CFG, horizon=2)
    x = torch.zeros(1, 1, 2, problem.knot_dim, dtype=torch.float64)
    x[..., :15] = start  # hold still, no forces: only gravity is unbalanced
    ev = problem.evaluate(x)
    names = problem.eq_names
    contact = ev.eq[..., [i for i, n in enumerate(names) if n == "contact"]]
    assert contact.abs().max() < 2e-3
    rolling = ev.eq[..., [i for i, n in enumerate(names) if n == "rolling"]]
    assert rolling.abs().max() < 1e-12  # nothing moves: no slip
    region = ev.ineq[..., problem.ineq_names.index("index_region")]
    assert (region < 0).all()
    fb = ev.eq[..., [i for i, n in enumerate(names) if n == "force_balance"]]
    sd = CFG["scene"]["screwdriver"]
    g = TASK.constraints.gravity * sum(sd[k] for k in ("shaft_mass", "handle_mass", "cap_mass"))
    torch.testing.assert_close(fb[0, 0, 0], torch.tensor([0.0, 0.0, -g], dtype=torch.float64))


def test_rolling_detects_slip_and_is_blind_to_normal_motion() -> None:
    """Moving a finger across the surface violates rolling; the object still."""
    start = planner_state(NOMINAL[None], torch.zeros(1, 3, dtype=torch.float64))
    problem = make_problem(TASK, "turn", start, CFG, horizon=1)
    x = torch.zeros(1, 1, 1, problem.knot_dim, dtype=torch.float64)
    x[..., :15] = start
    x[..., 4] += 0.05  # middle finger yaw joint: a sideways slide on the handle
    ev = problem.evaluate(x)
    roll = ev.eq[0, 0, 0, [i for i, n in enumerate(problem.eq_names) if n == "rolling"]].reshape(3, 2)
    assert roll[1].abs().max() > 1e-3  # the middle finger slips
    assert roll[0].abs().max() < 1e-12 and roll[2].abs().max() < 1e-12


def test_masks_switch_avoid_to_recontact_at_last_knot() -> None:
    gen = torch.Generator().manual_seed(3)
    problem = make_problem(TASK, "regrasp", _start(2, gen), CFG, horizon=5)
    ev = problem.evaluate(_random_particles(problem, 3, gen))
    rec = [i for i, n in enumerate(problem.eq_names) if n == "recontact"]
    av = [i for i, n in enumerate(problem.ineq_names) if n == "avoid_contact"]
    assert (ev.eq[:, :, :-1, rec] == 0).all() and (ev.eq[:, :, -1, rec] != 0).all()
    assert (ev.ineq[:, :, -1, av] == 0).all() and (ev.ineq[:, :, :-1, av] != 0).all()
    assert (ev.eq_jac_cur[:, :, :-1, rec] == 0).all()
    assert (ev.eq_jac_prev[:, :, 0] == 0).all() and (ev.ineq_jac_prev[:, :, 0] == 0).all()


def test_initial_particles() -> None:
    gen = torch.Generator().manual_seed(5)
    start = _start(3, gen)
    problem = make_problem(TASK, "turn", start, CFG)
    gens = [torch.Generator().manual_seed(10 + i) for i in range(3)]
    x = problem.initial_particles(16, gens)
    assert x.shape == (3, 16, 12, problem.knot_dim)
    lo, hi = problem.bounds()
    assert (x >= lo[:, None]).all() and (x <= hi[:, None]).all()
    # object held still, joints integrate dq, forces balance the object
    torch.testing.assert_close(x[..., 12:15], start[:, None, None, 12:15].expand(3, 16, 12, 3))
    q_prev = torch.cat([start[:, None, None, :12].expand(3, 16, 1, 12), x[:, :, :-1, :12]], 2)
    torch.testing.assert_close(problem.joint_targets(x), x[..., :12])
    torch.testing.assert_close(q_prev + x[..., 15:27], x[..., :12])
    ev = problem.evaluate(x, jacobians=False)
    fb = [i for i, n in enumerate(problem.eq_names) if n == "force_balance"]
    assert ev.eq[..., fb].abs().max() < 1e-12
    lay = problem.layout
    assert x[..., lay.force(0)].abs().mean() < 0.05 * x[..., lay.force(1)].abs().mean()  # index x 0.01
    dq_std = float(x[..., lay.dq].std())
    assert 0.015 < dq_std < 0.035
    # generator b drives problem b only
    again = problem.initial_particles(16, [torch.Generator().manual_seed(10 + i) for i in range(3)])
    torch.testing.assert_close(x, again)
    other = problem.initial_particles(16, [torch.Generator().manual_seed(99), *gens[1:]])
    assert not torch.equal(other[0], x[0])


def test_bounds() -> None:
    start = _start(2, torch.Generator().manual_seed(1))
    problem = make_problem(TASK, "turn", start, CFG)
    lo, hi = problem.bounds()
    assert lo.shape == hi.shape == (2, 12, problem.knot_dim)
    lim_lo, lim_hi = problem.hand.lower, problem.hand.upper
    planned = [0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15]
    torch.testing.assert_close(lo[0, 0, :12], lim_lo[planned] + 0.05)
    torch.testing.assert_close(hi[0, 0, :12], lim_hi[planned] - 0.05)
    assert torch.isinf(lo[..., 14]).all()
    assert hi[0, 0, 15:27].max() == pytest.approx(math.pi / 5)
    assert hi[0, 0, 27:].min() == 10.0 and lo[0, 0, 27:].max() == -10.0


def test_goal_from_zeta_and_start_yaw() -> None:
    start = _start(2, torch.Generator().manual_seed(2))
    turn = make_problem(TASK, "turn", start, CFG)
    torch.testing.assert_close(turn.goal[:, 2], start[:, 14] - math.pi / 2)
    assert (turn.goal[:, :2] == 0).all()
    zeta = torch.tensor([0.1, 0.2], dtype=torch.float64)
    torch.testing.assert_close(
        make_problem(TASK, "turn", start, CFG, zeta=zeta).goal[:, 2], zeta - math.pi / 2
    )
    torch.testing.assert_close(make_problem(TASK, "regrasp", start, CFG).goal[:, 2], start[:, 14])
    explicit = torch.tensor([[0.0, 0.1, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(make_problem(TASK, "turn", start, CFG, goal=explicit).goal, explicit)
    with pytest.raises(ValueError, match=r"goal \(B, 3\) with B = 2"):
        make_problem(TASK, "turn", start, CFG, goal=explicit[:, :2])


def test_float32_matches_float64() -> None:
    gen = torch.Generator().manual_seed(4)
    start = _start(2, gen)
    p64 = make_problem(TASK, "turn", start, CFG)
    p32 = make_problem(TASK, "turn", start.float(), CFG)
    assert p32.dtype == torch.float32
    x = _random_particles(p64, 2, gen)
    e64, e32 = p64.evaluate(x), p32.evaluate(x.float())
    for field in ("cost", "eq", "ineq", "eq_jac_cur", "ineq_jac_cur", "eq_jac_prev"):
        a, b = getattr(e64, field), getattr(e32, field).double()
        assert (a - b).abs().max() <= 1e-4 * max(1.0, float(a.abs().max())), field


def test_state_helpers_round_trip() -> None:
    q = torch.randn(4, 5, 16, dtype=torch.float64)
    q[..., 8:12] = torch.tensor(RING, dtype=torch.float64)
    euler = torch.randn(4, 5, 3, dtype=torch.float64)
    s = planner_state(q, euler)
    assert s.shape == (4, 5, 15)
    q2, e2 = split_state(s, RING)
    torch.testing.assert_close(q2, q)
    torch.testing.assert_close(e2, euler)
    torch.testing.assert_close(full_joints(planned_joints(q), RING), q)
    with pytest.raises(ValueError, match=r"\(\.\.\., 16\)"):
        planned_joints(torch.zeros(3, 12))
    with pytest.raises(ValueError, match=r"\(\.\.\., 15\)"):
        split_state(torch.zeros(3, 16), RING)
    with pytest.raises(ValueError, match=r"\(\.\.\., 12\)"):
        full_joints(torch.zeros(16), RING)


def test_bad_input_names_expected_shape() -> None:
    start = _start(2, torch.Generator().manual_seed(6))
    with pytest.raises(ValueError, match=r"start_state \(B, 15\).*\(\*, 15\).*\(2, 16\)"):
        make_problem(TASK, "turn", torch.zeros(2, 16, dtype=torch.float64), CFG)
    with pytest.raises(ValueError, match="start_state.*float32 or float64, got torch.int64"):
        make_problem(TASK, "turn", torch.zeros(2, 15, dtype=torch.int64), CFG)
    with pytest.raises(ValueError, match="dtype must be"):
        make_problem(TASK, "turn", start, CFG, dtype=torch.float16)
    with pytest.raises(ValueError, match=r"zeta \(B,\) with B = 2.*\(2\)"):
        make_problem(TASK, "turn", start, CFG, zeta=torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="horizon"):
        make_problem(TASK, "turn", start, CFG, horizon=0)
    with pytest.raises(ValueError, match="no sub-task 'twist'"):
        make_problem(TASK, "twist", start, CFG)
    problem = make_problem(TASK, "turn", start, CFG)
    with pytest.raises(ValueError, match=r"x \(B, N, T, nv\).*\(2, \*, 12, 39\).*\(2, 4, 11, 39\)"):
        problem.evaluate(torch.zeros(2, 4, 11, 39, dtype=torch.float64))
    with pytest.raises(ValueError, match="float32.*this problem is torch.float64"):
        problem.evaluate(torch.zeros(2, 4, 12, 39, dtype=torch.float32))
    with pytest.raises(ValueError, match="one generator per problem"):
        problem.initial_particles(4, [torch.Generator()])


def test_task_must_plan_the_three_fingers() -> None:
    data = copy.deepcopy(yaml.safe_load((CONFIG_DIR / "task.yaml").read_text(encoding="utf-8")))
    data["fingers"] = ["index", "thumb"]
    for s in data["sequence"]:
        s["mode"] = s["mode"][:2]
    for key in ("min_normal_force",):
        del data["constraints"][key]["middle"]
    del data["init"]["force_scale"]["middle"]
    task = task_from_dict(data, "two-finger task")
    with pytest.raises(
        ValueError, match="two-finger task: the trajectory problem plans fingers index, middle, thumb"
    ):
        make_problem(task, "turn", _start(1, torch.Generator().manual_seed(0)), CFG)


def test_squeezing_grasp_is_feasible_and_pulling_is_not() -> None:
    """At the nominal grasp, fingers pushing along -n satisfy friction and min force; pulling does not;
    an antipodal squeeze with the index pressing down balances the object with an upward pivot force."""
    start = planner_state(NOMINAL[None], torch.zeros(1, 3, dtype=torch.float64))
    problem = make_problem(TASK, "turn", start, CFG, horizon=1)
    lay = problem.layout
    x = torch.zeros(1, 1, 1, problem.knot_dim, dtype=torch.float64)
    x[..., :15] = start
    tips = problem.hand.fingertip_positions(full_joints(start[:, :12], RING))[0, [0, 1, 3]]
    normals = problem.screwdriver.sphere_contact_world(tips, start[0, 12:15], problem.hand.tip_radius).normal
    fmin = TASK.constraints.min_normal_force
    push = torch.tensor([fmin[f] + 0.5 for f in ("index", "middle", "thumb")], dtype=torch.float64)
    for j in range(3):
        x[..., lay.force(j)] = -push[j] * normals[j]
    ev = problem.evaluate(x, jacobians=False)
    for fam in ("friction", "min_force"):
        rows = [i for i, n in enumerate(problem.ineq_names) if n == fam]
        assert (ev.ineq[..., rows] < 0).all(), (fam, ev.ineq[..., rows])
    # close the object's force balance with the pivot force: it must push up, inside its cone
    fb = [i for i, n in enumerate(problem.eq_names) if n == "force_balance"]
    x[..., lay.env_force] = -ev.eq[..., fb]
    ev = problem.evaluate(x, jacobians=False)
    assert float(x[..., lay.env_force][..., 2]) > 0
    cone = [i for i, n in enumerate(problem.ineq_names) if n == "pivot_cone"]
    assert (ev.ineq[..., cone] < 0).all()
    assert ev.eq[..., fb].abs().max() < 1e-12
    for j in range(3):
        x[..., lay.force(j)] = push[j] * normals[j]  # pulling on the object
    ev = problem.evaluate(x, jacobians=False)
    rows = [i for i, n in enumerate(problem.ineq_names) if n == "min_force"]
    assert (ev.ineq[..., rows] > 0).all()


def test_joint_balance_commands_targets_into_the_object() -> None:
    """The dq that balances a pushing force moves each fingertip's target into the object."""
    start = planner_state(NOMINAL[None], torch.zeros(1, 3, dtype=torch.float64))
    problem = make_problem(TASK, "turn", start, CFG, horizon=1)
    lay = problem.layout
    x = torch.zeros(1, 1, 1, problem.knot_dim, dtype=torch.float64)
    x[..., :15] = start
    q16 = full_joints(start[:, :12], RING)
    tips, jac = problem.hand.fingertip_jacobians(q16)
    tips, jac = tips[0, [0, 1, 3]], jac[0, [0, 1, 3]][..., [0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15]]
    normals = problem.screwdriver.sphere_contact_world(tips, start[0, 12:15], problem.hand.tip_radius).normal
    for j in range(3):
        x[..., lay.force(j)] = -1.0 * normals[j]
    jb = [i for i, n in enumerate(problem.eq_names) if n == "joint_balance"]
    # joint_balance is linear in dq with d/d dq = K_p I: one Newton step solves it
    ev = problem.evaluate(x)
    x[..., lay.dq] -= ev.eq[..., jb] / CFG["scene"]["hand"]["kp"]
    assert problem.evaluate(x, jacobians=False).eq[..., jb].abs().max() < 1e-12
    dq = x[0, 0, 0, lay.dq]
    for j in range(3):
        assert float(normals[j] @ (jac[j] @ dq)) < 0, j


@pytest.mark.parametrize("bits", ALL_MODES, ids=lambda b: "".join(map(str, b)))
def test_equality_jacobian_has_full_row_rank(bits) -> None:
    """No equality row repeats another (a redundant row makes dC dC^T singular for the solver)."""
    gen = torch.Generator().manual_seed(11)
    problem = make_problem(MODES_TASK, "m" + "".join(map(str, bits)), _start(1, gen), CFG)
    ev = problem.evaluate(_random_particles(problem, 1, gen))
    t, ne, nv = problem.horizon, problem.num_eq, problem.knot_dim
    jac = torch.zeros(t * ne, t * nv, dtype=torch.float64)
    for k in range(t):
        jac[k * ne : (k + 1) * ne, k * nv : (k + 1) * nv] = ev.eq_jac_cur[0, 0, k]
        if k:
            jac[k * ne : (k + 1) * ne, (k - 1) * nv : k * nv] = ev.eq_jac_prev[0, 0, k]
    jac = jac[jac.abs().sum(1) > 0]  # rows masked at this knot (re-contact before T) are zero
    sv = torch.linalg.svdvals(jac)
    assert float(sv[-1]) > 1e-6 * float(sv[0]), (
        f"mode {bits}: rank deficient, smallest singular value {sv[-1]}"
    )
