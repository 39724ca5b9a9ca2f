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
