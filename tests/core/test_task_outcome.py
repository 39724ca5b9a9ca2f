"""The task outcome: one drop rule and one drop setting (sim.drop), old keys refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from avo_core.config import ConfigError, load_config
from avo_core.task.outcome import DropRule


def test_the_rule_reads_sim_drop() -> None:
    cfg = load_config(overrides={"sim": {"drop": {"max_tilt": 0.4, "max_fingertip_distance": 0.01}}})
    rule = DropRule.from_config(cfg)
    assert rule == DropRule(0.4, 0.01)
    tilt = np.array([0.1, 0.41, 0.1, 0.1])
    tips = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.011], [0.01, -0.002]])  # (B, F) m
    assert rule.dropped(tilt, tips).tolist() == [False, True, True, False]
    assert rule.tilted(0.41) and not rule.tilted(0.4)


@pytest.mark.parametrize("value", [0.0, -0.1, float("nan"), True, "tall"])
def test_a_drop_setting_that_is_not_positive_is_refused_naming_the_key(value) -> None:
    cfg = load_config()
    cfg["sim"]["drop"]["max_tilt"] = value
    with pytest.raises(ValueError, match="sim.drop.max_tilt must be a number > 0"):
        DropRule.from_config(cfg)


def test_the_old_sequencer_drop_key_is_refused_naming_the_new_one(tmp_path) -> None:
    params = tmp_path / "p.yaml"
    params.write_text("ros:\n  sequencer:\n    drop_tilt_rad: 0.5\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_config(params)
    msg = str(err.value)
    assert str(params) in msg and "'ros.sequencer.drop_tilt_rad' is no longer a setting" in msg
    assert "sim.drop.max_tilt" in msg and "ros.sequencer.abort_on_drop: false" in msg
