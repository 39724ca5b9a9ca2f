"""One configuration, read by the simulator, the planner and the hardware bridges alike.

The shipped defaults are the YAML files beside this module, one per section
(``scene.yaml`` -> ``cfg["scene"]``, ``solver.yaml`` -> ``cfg["solver"]``, ...).
A user's parameter file (``--params FILE``) is a YAML mapping with the same
sections; it may only override keys that exist in the defaults, so a typo is an
error naming the file and the key instead of a silently ignored setting.
"""

from __future__ import annotations

import copy
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).resolve().parent

Config = dict[str, Any]


class ConfigError(ValueError):
    """A configuration file is malformed or names a key that does not exist."""


def _read_yaml(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return yaml.safe_load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a YAML parameter file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read it ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file, so not a YAML parameter file") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None


def default_sections() -> list[str]:
    """Names of the shipped sections (one YAML file each)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


# Keys that were moved or removed: a parameter file that still sets one is refused with the key
# to use instead (dotted old key -> what to do).
RETIRED_KEYS: dict[str, str] = {
    "sim.node.commands.require_all_joints": (
        "the sim bridge follows the hand's command policy (any subset of joints; "
        "hardware.command.max_step, hardware.command.out_of_range); remove it"
    ),
    "ros.sequencer.drop_tilt_rad": (
        "the drop tilt is sim.drop.max_tilt, one setting for the sim, the evaluation, the demo and "
        "the sequencer; set that key instead (or ros.sequencer.abort_on_drop: false to let a task "
        "run on past a drop)"
    ),
}


def _merge(base: Config, override: Mapping[str, Any], source: str, where: str = "") -> None:
    for key, value in override.items():
        dotted = f"{where}.{key}" if where else str(key)
        if dotted in RETIRED_KEYS:
            raise ConfigError(f"{source}: '{dotted}' is no longer a setting: {RETIRED_KEYS[dotted]}")
        if key not in base:
            allowed = ", ".join(sorted(map(str, base))) or "(none)"
            raise ConfigError(f"{source}: unknown key '{dotted}'; allowed here: {allowed}")
        if isinstance(base[key], dict) and not base[key].get("__open__", False):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: '{dotted}' must be a mapping, got {value!r}")
            _merge(base[key], value, source, dotted)
        else:
            wrong = _wrong_kind(base[key], value)
            if wrong:
                raise ConfigError(
                    f"{source}: '{dotted}' must be {wrong}, like its default {base[key]!r}; got {value!r}"
                )
            base[key] = copy.deepcopy(value)


def _is_number(value: Any) -> bool:
    """A number, or a string that ``float()`` reads: YAML 1.1 reads ``1.0e3`` or ``1e-3`` (no
    sign in the exponent, or no dot) as a string, and the code converts settings with float()."""
    if isinstance(value, bool):
        return False
    if isinstance(value, numbers.Real):
        return True
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return False
        return True
    return False


def _wrong_kind(default: Any, value: Any) -> str | None:
    """What ``value`` should have been when it is not of its default's kind, else None.

    Kinds: true/false; a number (numeric strings count, see _is_number); a string (a number is
    taken too: a CAN channel can be an integer); a list (or tuple). Null is always allowed: it
    switches a setting off where the code allows that (task.constraints.max_object_step, a mode's
    checkpoint), and defaults that are null or mappings take anything."""
    if value is None or default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "true or false"
    if _is_number(default):
        return None if _is_number(value) else "a number"
    if isinstance(default, str):
        return None if isinstance(value, str) or _is_number(value) else "a string"
    if isinstance(default, (list, tuple)):
        return None if isinstance(value, (list, tuple)) else "a list"
    return None


def load_config(params: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Load the shipped defaults, then apply a parameter file and in-code overrides.

    Returns a plain nested dict: ``cfg["sim"]["dt"]``.
    """
    cfg: Config = {}
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        data = _read_yaml(path)
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        cfg[path.stem] = data
    if params is not None:
        path = Path(params)
        data = _read_yaml(path)
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: expected a mapping of sections ({', '.join(cfg)})")
        _merge(cfg, data, str(path))
    if overrides:
        _merge(cfg, overrides, "overrides")
    return cfg
