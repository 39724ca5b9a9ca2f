from pathlib import Path

import pytest
import torch

from avo_core.config import load_config
from avo_core.value import (
    CheckpointError,
    ValueCost,
    ValueEnsemble,
    ensemble_from_config,
    load_checkpoint,
    load_mode_ensembles,
    save_checkpoint,
    trajectory_value_cost,
)

D64 = torch.float64


def make(zeta_dim: int = 1, members: int = 5, hidden: int = 7, seed: int = 0) -> ValueEnsemble:
    gen = torch.Generator().manual_seed(seed)
    ens = ValueEnsemble(
        members, hidden, 15, zeta_dim, "turn" if zeta_dim else "regrasp", generator=gen, dtype=D64
    )
    d = ens.input_dim
    ens.set_normalisation(
        torch.randn(d, generator=gen, dtype=D64) * 0.3,
        torch.rand(d, generator=gen, dtype=D64) + 0.5,
        1.7,
        0.8,
    )
    return ens


def per_member_loop(ens: ValueEnsemble, states: torch.Tensor, knots: torch.Tensor, zeta) -> torch.Tensor:
    """Reference: each member as a plain MLP, one at a time. states (K, 15) -> (M, K)."""
    u = ens.assemble_inputs(states, knots, zeta)
    un = (u - ens.input_mean) / ens.input_std
    out = []
    for m in range(ens.num_members):
        h = torch.relu(un @ ens.w1[m] + ens.b1[m])
        out.append((h @ ens.w2[m] + ens.b2[m]) * ens.target_std + ens.target_mean)
    return torch.stack(out)


def test_shapes_over_arbitrary_leading_dims() -> None:
    ens = make()
    states = torch.randn(3, 4, 6, 15, dtype=D64)
    knots = torch.arange(6, dtype=D64)
    zeta = torch.randn(3, 1, 1, 1, dtype=D64)
    assert ens(states, knots, zeta).shape == (5, 3, 4, 6)
    st = ens.evaluate(states, knots, zeta, gradients=True)
    assert st.mean.shape == (3, 4, 6) and st.variance.shape == (3, 4, 6)
    assert st.mean_grad.shape == (3, 4, 6, 15) and st.variance_grad.shape == (3, 4, 6, 15)
    cost, grad, _ = trajectory_value_cost(ens, states, knots, zeta, 3.3, 5.4)
    assert cost.shape == (3, 4) and grad.shape == (3, 4, 6, 15)


def test_batched_equals_per_member_loop_and_statistics() -> None:
    ens = make(members=6)
    states = torch.randn(40, 15, dtype=D64)
    knots = torch.randint(0, 12, (40,)).to(D64)
    zeta = torch.randn(40, 1, dtype=D64)
    ref = per_member_loop(ens, states, knots, zeta)
    assert torch.allclose(ens(states, knots, zeta), ref, atol=1e-12)
    st = ens.evaluate(states, knots, zeta)
    assert torch.allclose(st.mean, ref.mean(0), atol=1e-12)
    assert torch.allclose(st.variance, ref.var(0, unbiased=False), atol=1e-12)
    # members differ by initialisation, so the ensemble variance is not zero
    assert bool((st.variance > 1e-6).all())


def test_gradients_match_finite_differences() -> None:
    ens = make(members=4, hidden=9, seed=3)
    states = torch.randn(8, 15, dtype=D64)
    knots = torch.arange(8, dtype=D64)
    zeta = torch.tensor([[0.4]], dtype=D64)
    st = ens.evaluate(states, knots, zeta, gradients=True)
    eps = 1e-6
    fd_mean = torch.zeros_like(states)
    fd_var = torch.zeros_like(states)
    for d in range(15):
        dp = torch.zeros_like(states)
        dp[:, d] = eps
        hi = ens.evaluate(states + dp, knots, zeta)
        lo = ens.evaluate(states - dp, knots, zeta)
        fd_mean[:, d] = (hi.mean - lo.mean) / (2 * eps)
        fd_var[:, d] = (hi.variance - lo.variance) / (2 * eps)
    assert torch.allclose(st.mean_grad, fd_mean, atol=1e-6, rtol=1e-5)
    assert torch.allclose(st.variance_grad, fd_var, atol=1e-6, rtol=1e-5)


def test_value_cost_hook_gradient_through_states_of() -> None:
    """ExtraCost over solver variables: a nonlinear states_of, knot offsets per problem, FD check."""
    ens = make(members=3, hidden=6, seed=5)
    b, n, t, nv = 2, 3, 4, 18
    lin = torch.randn(nv, 15, dtype=D64) * 0.4

    def states_of(x: torch.Tensor) -> torch.Tensor:
        return torch.sin(x) @ lin

    vc = ValueCost(
        ens,
        2.0,
        7.0,
        states_of,
        zeta=torch.tensor([[0.1], [-0.3]], dtype=D64),
        knot_start=torch.tensor([0, 5]),
    )
    x = torch.randn(b, n, t, nv, dtype=D64)
    cost, grad = vc(x)
    assert cost.shape == (b, n) and grad.shape == x.shape
    assert not grad.requires_grad
    # the cost equals the direct J_V with explicit knot indices
    knots = torch.stack([torch.arange(4), torch.arange(5, 9)]).to(D64).reshape(2, 1, 4)
    direct, _, _ = trajectory_value_cost(ens, states_of(x), knots, vc.zeta.reshape(2, 1, 1, 1), 2.0, 7.0)
    assert torch.allclose(cost, direct, atol=1e-12)
    eps = 1e-6
    idx = [(0, 1, 2, 3), (1, 2, 0, 17), (1, 0, 3, 9)]
    for i in idx:
        dx = torch.zeros_like(x)
        dx[i] = eps
        fd = (vc(x + dx)[0] - vc(x - dx)[0]) / (2 * eps)
        assert torch.allclose(fd[i[0], i[1]], grad[i], atol=1e-6, rtol=1e-5)
        # other particles do not depend on this variable
        mask = torch.ones(b, n, dtype=torch.bool)
        mask[i[0], i[1]] = False
        assert torch.allclose(fd[mask], torch.zeros_like(fd[mask]), atol=1e-8)


def test_normalisation_is_applied_and_floored() -> None:
    ens = ValueEnsemble(2, 4, 15, 0, generator=torch.Generator().manual_seed(1), dtype=D64)
    gen = torch.Generator().manual_seed(2)
    states = torch.randn(50, 15, generator=gen, dtype=D64) * 3 + 2
    states[:, 4] = 0.25  # constant feature: std floored, not zero
    knots = torch.randint(0, 10, (50,), generator=gen).to(D64)
    targets = torch.rand(50, generator=gen, dtype=D64) * 5
    ens.fit_normalisation(states, knots, None, targets, std_floor=1e-5)
    assert ens.input_std[4].item() == pytest.approx(1e-5)
    u = ens.assemble_inputs(states, knots, None)
    un = (u - ens.input_mean) / ens.input_std
    cols = [c for c in range(16) if c != 4]
    assert torch.allclose(un[:, cols].mean(0), torch.zeros(15, dtype=D64), atol=1e-10)
    assert torch.allclose(un[:, cols].std(0, unbiased=False), torch.ones(15, dtype=D64), atol=1e-10)
    zt = ens.normalise_targets(targets)
    assert zt.mean().abs().item() < 1e-10 and zt.std(unbiased=False).item() == pytest.approx(1.0)
    # outputs come back in target units: with zero output weights every member returns target_mean
    with torch.no_grad():
        ens.w2.zero_()
        ens.b2.zero_()
    assert torch.allclose(ens(states, knots), targets.mean().expand(2, 50), atol=1e-12)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    ens = make(members=4, hidden=5, seed=7)
    path = save_checkpoint(ens, tmp_path / "sub" / "turn.pt", metadata={"seed": 7, "trials": 10})
    back = load_checkpoint(path, expected_state_dim=15, expected_zeta_dim=1, expected_mode="turn", dtype=D64)
    states = torch.randn(9, 15, dtype=D64)
    knots = torch.arange(9, dtype=D64)
    zeta = torch.randn(9, 1, dtype=D64)
    assert torch.equal(back(states, knots, zeta), ens(states, knots, zeta))
    assert back.architecture() == ens.architecture()
    assert torch.load(path, weights_only=True)["metadata"] == {"seed": 7, "trials": 10}


def test_checkpoint_errors_name_path_and_mismatch(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=str(bad)):
        load_checkpoint(bad)
    path = save_checkpoint(make(zeta_dim=0), tmp_path / "regrasp.pt")
    with pytest.raises(CheckpointError, match="zeta size 0, the configuration expects 1"):
        load_checkpoint(path, expected_zeta_dim=1)
    with pytest.raises(CheckpointError, match="trained for mode 'regrasp'"):
        load_checkpoint(path, expected_mode="turn")


def test_bad_inputs_are_rejected() -> None:
    ens = make(zeta_dim=1)
    with pytest.raises(ValueError, match="states must end in 15"):
        ens.evaluate(torch.zeros(3, 12), torch.zeros(3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="needs zeta"):
        ens.evaluate(torch.zeros(3, 15), torch.zeros(3), None)
    with pytest.raises(ValueError, match="knot indices"):
        ens.evaluate(torch.zeros(3, 15), torch.zeros(4), torch.zeros(3, 1))


def test_config_sizes_and_mode_loading(tmp_path: Path) -> None:
    cfg = load_config()
    v = cfg["value"]
    assert (
        v["num_members"] == 16
        and v["modes"]["turn"]["hidden"] == 32
        and v["modes"]["regrasp"]["hidden"] == 24
    )
    turn = ensemble_from_config(cfg, "turn")
    assert (turn.num_members, turn.hidden, turn.input_dim) == (16, 32, 17)
    # the shipped checkpoints load, with the configured sizes
    shipped = load_mode_ensembles(cfg)
    assert sorted(shipped) == ["regrasp", "turn"]
    assert [(e.num_members, e.hidden, e.input_dim) for e in (shipped["turn"], shipped["regrasp"])] == [
        (16, 32, 17),
        (16, 24, 16),
    ]
    path = save_checkpoint(turn, tmp_path / "turn.pt")
    modes = {"turn": {"checkpoint": str(path)}, "regrasp": {"checkpoint": None}}
    loaded = load_mode_ensembles(load_config(overrides={"value": {"modes": modes}}))
    assert list(loaded) == ["turn"] and loaded["turn"].hidden == 32
    cfg3 = load_config(overrides={"value": {"modes": {"regrasp": {"checkpoint": str(path)}}}})
    with pytest.raises(CheckpointError, match="zeta size 1, the configuration expects 0"):
        load_mode_ensembles(cfg3)


def test_value_cost_with_float32_ensemble_and_float64_solver_variables() -> None:
    ens = ValueEnsemble(3, 5, 15, 0, "regrasp", generator=torch.Generator().manual_seed(0))  # float32
    vc = ValueCost(ens, 5.0, 50.0, lambda x: x[..., :15], knot_start=2)
    x = torch.randn(2, 4, 6, 20, dtype=D64)
    cost, grad = vc(x)
    assert cost.dtype == D64 and grad.dtype == D64 and cost.shape == (2, 4)
    assert torch.all(grad[..., 15:] == 0) and torch.any(grad[..., :15] != 0)


def test_value_cost_state_columns_fast_path_equals_autograd_path() -> None:
    ens = make(members=4, hidden=6, seed=11)
    cols = [3, 0, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
    zeta = torch.tensor([[0.3], [0.1]], dtype=D64)
    fast = ValueCost(ens, 3.3, 5.4, zeta=zeta, knot_start=torch.tensor([1, 4]), state_columns=cols)
    slow = ValueCost(ens, 3.3, 5.4, lambda x: x[..., cols], zeta=zeta, knot_start=torch.tensor([1, 4]))
    x = torch.randn(2, 3, 5, 22, dtype=D64)
    (cf, gf), (cs, gs) = fast(x), slow(x)
    assert torch.allclose(cf, cs, atol=1e-12) and torch.allclose(gf, gs, atol=1e-12)
    assert torch.all(gf[..., [1, 2, 4, 5, 6, 20, 21]] == 0)
    with pytest.raises(ValueError, match="exactly one"):
        ValueCost(ens, 1.0, 1.0)
    with pytest.raises(ValueError, match="15 distinct columns"):
        ValueCost(ens, 1.0, 1.0, state_columns=[0] * 15)
