"""J_V once: ValueCost over any evaluator, and its policy for an evaluator that cannot answer."""

from __future__ import annotations

import pytest
import torch

from avo_core.value import (
    LogOnce,
    ValueCost,
    ValueEnsemble,
    ValueStats,
    ValueUnavailable,
    select_members,
    trajectory_value_cost,
)


def _ensemble() -> ValueEnsemble:
    ens = ValueEnsemble(4, 8, 15, 1, "turn", generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ens.set_normalisation(
        torch.zeros(17, dtype=torch.float64), torch.full((17,), 0.5, dtype=torch.float64), 1, 2
    )
    return ens


class Counting:
    """Another evaluator of the same statistics (as the value service is): counts its queries."""

    def __init__(self, ens: ValueEnsemble, fail: str | None = None) -> None:
        self.ens, self.fail, self.queries = ens, fail, 0
        self.state_dim, self.zeta_dim = ens.state_dim, ens.zeta_dim

    def evaluate(self, states, knots, zeta=None, gradients=False) -> ValueStats:  # type: ignore[no-untyped-def]
        self.queries += 1
        if self.fail:
            raise ValueUnavailable(self.fail)
        return self.ens.evaluate(states, knots, zeta, gradients=gradients)


def _x() -> torch.Tensor:
    return 0.3 * torch.randn(2, 3, 4, 20, generator=torch.Generator().manual_seed(1), dtype=torch.float64)


def test_any_evaluator_gives_the_same_j_v_knots_and_zeta() -> None:
    ens = _ensemble()
    zeta = torch.tensor([[0.4], [-0.2]], dtype=torch.float64)
    x = _x()
    cols = list(range(15))
    for evaluator in (ens, Counting(ens), select_members(ens, [1])):
        cost, grad = ValueCost(evaluator, 3.3, 5.4, zeta=zeta, knot_start=2, state_columns=cols)(x)
        knots = (2 + torch.arange(4, dtype=torch.float64)).reshape(1, 1, 4)
        want, want_grad, _ = trajectory_value_cost(
            evaluator, x[..., :15], knots, zeta.reshape(2, 1, 1, 1), 3.3, 5.4
        )
        assert torch.equal(cost, want) and torch.equal(grad[..., :15], want_grad)
        assert torch.all(grad[..., 15:] == 0)


def test_a_failing_evaluator_switches_the_term_off_for_the_solve() -> None:
    evaluator = Counting(_ensemble(), fail="service /v is not available")
    logged: list[str] = []
    once = LogOnce(logged.append)
    cost = ValueCost(evaluator, 1.0, 1.0, zeta=torch.zeros(1, 1), state_columns=range(15), on_failure=once)
    x = _x()
    for _ in range(3):  # asked once, then off for the rest of the solve
        c, g = cost(x)
        assert torch.all(c == 0) and torch.all(g == 0) and c.shape == (2, 3)
    assert evaluator.queries == 1 and cost.calls == 1 and cost.error == "service /v is not available"
    assert cost.last_cost is None
    cost.begin_solve()  # the next solve asks again; the same reason is not logged twice
    assert cost.error is None
    cost(x)
    assert evaluator.queries == 2 and logged == ["value term off for this solve: service /v is not available"]
    evaluator.fail = None
    cost.begin_solve()
    c, _ = cost(x)
    assert cost.error is None and torch.all(c != 0) and torch.equal(cost.last_cost, c)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="exactly one of states_of and state_columns"):
        ValueCost(_ensemble(), 1.0, 1.0)
    with pytest.raises(ValueError, match="15 distinct columns"):
        ValueCost(Counting(_ensemble()), 1.0, 1.0, state_columns=[0] * 15)


def test_value_terms_of_avo_and_single_vf() -> None:
    from avo_core.config import load_config
    from avo_core.methods import ValueTerm, value_terms
    from avo_core.task import task_from_config

    cfg = load_config()
    task = task_from_config(cfg)
    turn = cfg["value"]["modes"]["turn"]
    assert value_terms("avo", cfg, task)["turn"] == ValueTerm("turn", turn["alpha"], turn["beta"], 1, None)
    single = value_terms("single_vf", cfg, task)["regrasp"]
    assert single.members == (cfg["value"]["single_vf"]["member"],) and single.beta == 0.0
    from avo_core.config import ConfigError

    # refused at load; a dict changed after the load is refused by the method too
    with pytest.raises(ConfigError, match=r"'value\.single_vf\.member' is 16, .* \(members 0\.\.15\)"):
        load_config(overrides={"value": {"single_vf": {"member": 16}}})
    bad = load_config()
    bad["value"]["single_vf"]["member"] = 16
    with pytest.raises(ValueError, match=r"value\.single_vf\.member 16 is not a member .* 0\.\.15"):
        value_terms("single_vf", bad, task)
