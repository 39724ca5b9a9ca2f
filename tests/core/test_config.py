from pathlib import Path

import pytest

from avo_core.config import ConfigError, load_config


def test_unknown_key_in_params_is_rejected_with_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "params.yaml"
    bad.write_text("nonexistent_section:\n  x: 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert str(bad) in str(info.value)
    assert "nonexistent_section" in str(info.value)


def test_params_file_must_be_a_mapping(tmp_path: Path) -> None:
    bad = tmp_path / "params.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(bad)


def test_a_params_path_that_is_no_yaml_text_file_is_named(tmp_path: Path) -> None:
    binary = tmp_path / "model.pt"
    binary.write_bytes(b"\x80\x02\xff\xfe binary")
    for path, said in (
        (tmp_path, "is a directory, not a YAML parameter file"),
        (binary, "not a UTF-8 text file"),
        (tmp_path / "missing.yaml", "file not found"),
    ):
        with pytest.raises(ConfigError, match=said) as info:
            load_config(path)
        assert str(path) in str(info.value)


def test_an_override_must_keep_its_defaults_kind(tmp_path: Path) -> None:
    bad = tmp_path / "params.yaml"
    for text, said in (
        ("value:\n  train:\n    epochs: abc\n", "'value.train.epochs' must be an integer >= 1"),
        ("hardware:\n  can:\n    bitrate: fast\n", "'hardware.can.bitrate' must be an integer > 0"),
        ("solver:\n  freeze_at_bounds: 1\n", "'solver.freeze_at_bounds' must be true or false"),
        ("task:\n  fingers: index\n", "'task.fingers' must be a list"),
    ):
        bad.write_text(text, encoding="utf-8")
        with pytest.raises(ConfigError, match=said) as info:
            load_config(bad)
        assert str(bad) in str(info.value)
    # numbers stay numbers whichever way they are written (YAML reads 1e-3 as a string, which the
    # code converts), a string setting takes a number (an integer CAN channel), null switches off
    bad.write_text(
        "value:\n  train:\n    epochs: 3.0\n    lr: 1e-3\nsolver:\n  penalty_weight: 100000.0\n"
        "hardware:\n  can:\n    channel: 0\ntask:\n  constraints:\n    max_object_step: null\n"
    )
    cfg = load_config(bad)
    assert cfg["value"]["train"]["epochs"] == 3.0 and float(cfg["value"]["train"]["lr"]) == 1e-3
    assert cfg["solver"]["penalty_weight"] == 1e5  # its default is written 1.0e6: a string to YAML
    assert cfg["hardware"]["can"]["channel"] == 0 and cfg["task"]["constraints"]["max_object_step"] is None
    assert load_config(overrides={"task": {"fingers": ("index", "middle", "thumb")}})["task"]["fingers"]
