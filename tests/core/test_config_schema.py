"""The typed settings: every section's schema refuses, at load, a value the code cannot take."""

import shutil
from pathlib import Path

import pytest

import avo_core.config as config
from avo_core.config import ConfigError, load_config, load_settings, section, settings_of, shipped_defaults
from avo_core.config.schema import SECTIONS, Settings

# (section, params YAML, dotted key, what the refusal says the key must be): at least one key per
# section, null where the code cannot take null and out of range elsewhere.
REFUSED = [
    ("commands", "commands:\n  torch_threads: -1\n", "commands.torch_threads", "an integer >= 0"),
    ("commands", "commands:\n  budget: huge\n", "commands.budget", "not a budget of solver.budgets"),
    ("diffusion", "diffusion:\n  train:\n    lr: 0\n", "diffusion.train.lr", "a number > 0"),
    (
        "diffusion",
        "diffusion:\n  schedule:\n    sampling_steps: 1000\n",
        "diffusion.schedule.sampling_steps",
        "more than num_train_timesteps",
    ),
    ("hardware", "hardware:\n  command:\n    max_step: null\n", "hardware.command.max_step", "a number > 0"),
    (
        "hardware",
        "hardware:\n  driver:\n    home: [0.0, 0.5]\n",
        "hardware.driver.home",
        "a list of 16 numbers",
    ),
    (
        "hardware",
        "hardware:\n  fault:\n    relax_fraction: 1.0\n",
        "hardware.fault.relax_fraction",
        "a number in [0, 1)",
    ),
    ("ros", "ros:\n  planner:\n    max_state_age_s: -0.1\n", "ros.planner.max_state_age_s", "a number > 0"),
    ("ros", "ros:\n  network:\n    domain_id: 300\n", "ros.network.domain_id", "an integer in [0, 232]"),
    (
        "ros",
        "ros:\n  planner:\n    value_source: null\n",
        "ros.planner.value_source",
        "'service' or 'local'",
    ),
    (
        "runner",
        "runner:\n  planner:\n    deadline: never\n",
        "runner.planner.deadline",
        "'anytime' or 'hold'",
    ),
    ("scene", "scene:\n  hand:\n    base_quat: [0, 0, 1]\n", "scene.hand.base_quat", "a list of 4 numbers"),
    (
        "scene",
        "scene:\n  screwdriver:\n    handle_mass: 0\n",
        "scene.screwdriver.handle_mass",
        "a number > 0",
    ),
    ("sim", "sim:\n  dt: -1\n", "sim.dt", "a number > 0"),
    (
        "sim",
        "sim:\n  node:\n    vicon:\n      dropout: 1.5\n",
        "sim.node.vicon.dropout",
        "a number in [0, 1]",
    ),
    ("solver", "solver:\n  num_particles: 0\n", "solver.num_particles", "an integer >= 1"),
    ("solver", "solver:\n  step_size: null\n", "solver.step_size", "a number > 0"),
    (
        "task",
        "task:\n  constraints:\n    force_bound: null\n",
        "task.constraints.force_bound",
        "a number > 0",
    ),
    (
        "task",
        "task:\n  constraints:\n    max_object_step: 0\n",
        "task.constraints.max_object_step",
        "a number > 0, or null (null: no limit)",
    ),
    ("value", "value:\n  modes:\n    turn:\n      alpha: null\n", "value.modes.turn.alpha", "a number >= 0"),
    ("value", "value:\n  single_vf:\n    member: 16\n", "value.single_vf.member", "num_members = 16"),
]


def test_every_section_has_a_refusal_case() -> None:
    assert {case[0] for case in REFUSED} == set(SECTIONS) == set(config.default_sections())


@pytest.mark.parametrize(("sec", "text", "key", "said"), REFUSED, ids=[c[2] for c in REFUSED])
def test_a_bad_value_is_refused_at_load_naming_file_and_key(
    tmp_path: Path, sec: str, text: str, key: str, said: str
) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(params)
    message = str(info.value)
    assert message.startswith(f"{params}: '{key}' "), message
    assert said in message, message


def test_the_refusal_says_expected_default_and_value(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("sim:\n  reset:\n    max_attempts: 2.5\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_config(params)
    assert str(info.value) == (
        f"{params}: 'sim.reset.max_attempts' must be an integer >= 1, like its default 10; got 2.5"
    )


def test_the_file_named_is_the_one_the_bad_value_came_from(tmp_path: Path, monkeypatch) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("sim:\n  dt: 0.002\n", encoding="utf-8")
    # an override's bad value is the override's, even with a params file beside it
    with pytest.raises(ConfigError, match=r"^overrides: 'solver\.clip\.per' must be 'particle' or 'knot'"):
        load_config(params, overrides={"solver": {"clip": {"per": "row"}}})
    # a list item: the file that set the list
    params.write_text("task:\n  sequence:\n    - {name: turn, mode: [1, 1, 1], horizon: 0, goal: {}}\n")
    with pytest.raises(
        ConfigError, match=rf"^{params}: 'task\.sequence\[0\]\.horizon' must be an integer >= 1"
    ):
        load_config(params)
    # a rule across sections names the file that set the key it names
    params.write_text("ros:\n  planner:\n    budget: fast\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=rf"^{params}: 'ros\.planner\.budget' is 'fast', not a budget"):
        load_config(params)
    # a bad shipped default names the shipped YAML
    shipped = tmp_path / "config"
    shutil.copytree(config.CONFIG_DIR, shipped)
    sim = shipped / "sim.yaml"
    sim.write_text(sim.read_text(encoding="utf-8").replace("solver_iterations: 50", "solver_iterations: 0"))
    monkeypatch.setattr(config, "CONFIG_DIR", shipped)
    with pytest.raises(ConfigError, match=rf"^{sim}: 'sim\.solver_iterations' must be an integer >= 1"):
        load_config()


def test_null_is_taken_where_the_code_takes_it(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(
        "task:\n  constraints:\n    max_object_step: null\n    cap_finger: null\n"
        "value:\n  modes:\n    turn:\n      checkpoint: null\n"
        "diffusion:\n  modes:\n    turn:\n      checkpoint: null\n"
        "ros:\n  planner:\n    budget: null\n    action_duration_s: null\n    torch_threads: null\n"
        "hardware:\n  emulator:\n    initial: null\n  wonik:\n    controller_joints: null\n",
        encoding="utf-8",
    )
    s = load_settings(params)
    assert s.task.constraints.max_object_step is None and s.value.modes["turn"].checkpoint is None
    assert s.ros.planner.budget is None and s.hardware.emulator.initial is None


def test_the_typed_view_converts_as_the_code_did() -> None:
    cfg = load_config()
    s = load_settings()
    assert isinstance(s, Settings) and s == settings_of(cfg)
    # YAML reads 1.0e6 as a string; the dict keeps it as written, the typed view is the float
    assert cfg["solver"]["penalty_weight"] == "1.0e6" and s.solver.penalty_weight == 1e6
    assert s.sim.dt == float(cfg["sim"]["dt"]) and s.solver.budgets["low"]["turn"].first == 50
    assert section(cfg, "solver") == s.solver == section(cfg["solver"], "solver")
    with pytest.raises(ConfigError, match=r"'solver\.linalg' must be 'dense' or 'structured'"):
        section(dict(cfg["solver"], linalg="sparse"), "solver")


def test_shipped_defaults_are_a_copy_the_caller_may_change() -> None:
    one = shipped_defaults("solver")
    one["budgets"]["low"]["turn"]["first"] = -5
    assert shipped_defaults("solver")["budgets"]["low"]["turn"]["first"] == 50
    assert load_config()["solver"]["budgets"]["low"]["turn"]["first"] == 50
    with pytest.raises(ConfigError, match="unknown section 'solvers'"):
        shipped_defaults("solvers")
