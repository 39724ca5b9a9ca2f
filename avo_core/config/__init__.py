"""One configuration, read by the simulator, the planner and the hardware bridges alike.

The shipped defaults are the YAML files beside this module, one per section
(``scene.yaml`` -> ``cfg["scene"]``, ``solver.yaml`` -> ``cfg["solver"]``, ...).
A user's parameter file (``--params FILE``) is a YAML mapping with the same
sections; it may only override keys that exist in the defaults, so a typo is an
error naming the file and the key instead of a silently ignored setting.

The merged configuration is checked once, at load, against the typed schema of
:mod:`avo_core.config.schema` (kinds, ranges, what may be null): a refused value is a
ConfigError naming the file it came from (the params file, the shipped YAML, or
"overrides") and its dotted key. :func:`load_config` returns the nested dict every caller
reads; :func:`load_settings` the same configuration typed, and :func:`section` the typed view
of one section of a dict a caller was handed.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from pydantic import ValidationError

    from avo_core.config.schema import Settings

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


def _merge(
    base: Config,
    override: Mapping[str, Any],
    source: str,
    where: str = "",
    sources: dict[str, str] | None = None,
) -> None:
    """Apply ``override`` onto ``base`` (in place); ``sources`` records the file of each key set."""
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
            _merge(base[key], value, source, dotted, sources)
        else:
            base[key] = copy.deepcopy(value)
            if sources is not None:
                sources[dotted] = source


def _section_file(path: Path) -> dict[str, Any]:
    """One shipped section as parsed (shared: never change it), parsed again only when the file
    changes (size or mtime), so that loading the configuration again does not re-read the YAML."""
    st = path.stat()
    stamp = (st.st_mtime_ns, st.st_size)
    cached = _PARSED.get(str(path))
    if cached is None or cached[0] != stamp:
        data = _read_yaml(path)
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        cached = (stamp, data)
        _PARSED[str(path)] = cached
    return cached[1]


_PARSED: dict[str, tuple[tuple[int, int], dict[str, Any]]] = {}


def _parsed() -> tuple[Config, dict[str, str]]:
    """The shipped defaults as parsed (shared: never change them) and each section's YAML file."""
    paths = sorted(CONFIG_DIR.glob("*.yaml"))
    return {p.stem: _section_file(p) for p in paths}, {p.stem: str(p) for p in paths}


def _shipped() -> tuple[Config, dict[str, str]]:
    """A fresh deep copy of the shipped defaults, and each section's YAML file."""
    cfg, files = _parsed()
    return copy.deepcopy(cfg), files


def shipped_defaults(section: str | None = None) -> Any:
    """The shipped defaults as parsed (no --params, not checked), or one section of them: a deep
    copy, the caller's to change. For help texts and tools that only read a default."""
    if section is None:
        return _shipped()[0]
    path = CONFIG_DIR / f"{section}.yaml"
    if not path.is_file():
        raise ConfigError(f"unknown section '{section}'; sections: {', '.join(default_sections())}")
    return copy.deepcopy(_section_file(path))


def _merged(params: str | Path | None, overrides: Mapping[str, Any] | None) -> tuple[Config, dict[str, str]]:
    """The merged configuration and the source of every key a params file or override set."""
    cfg, files = _shipped()
    sources: dict[str, str] = dict(files)
    if params is not None:
        path = Path(params)
        data = _read_yaml(path)
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: expected a mapping of sections ({', '.join(cfg)})")
        _merge(cfg, data, str(path), sources=sources)
    if overrides:
        _merge(cfg, overrides, "overrides", sources=sources)
    return cfg, sources


def load_config(params: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Load the shipped defaults, then apply a parameter file and in-code overrides.

    Returns a plain nested dict: ``cfg["sim"]["dt"]``, every value as written (checked against
    the schema of :mod:`avo_core.config.schema`; ConfigError naming the file and key otherwise).
    :func:`load_settings` gives the same configuration typed.
    """
    cfg, sources = _merged(params, overrides)
    _validate(cfg, sources)
    return cfg


def load_settings(params: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Settings:
    """:func:`load_config`, typed: ``load_settings().sim.dt`` is a float > 0."""
    cfg, sources = _merged(params, overrides)
    return _validate(cfg, sources)


def settings_of(cfg: Mapping[str, Any], source: str = "the configuration") -> Settings:
    """The typed view of a configuration dict a caller holds (e.g. one it was handed)."""
    return _validate(cfg, {name: source for name in cfg})


def section(cfg: Mapping[str, Any], name: str, source: str = "the configuration") -> Any:
    """The typed view of one section of a configuration dict: ``section(cfg, "solver").step_size``.

    ``cfg`` is either the whole configuration (``cfg[name]`` is used) or the section itself."""
    from pydantic import ValidationError

    from avo_core.config.schema import SECTIONS

    if name not in SECTIONS:
        raise ConfigError(f"unknown section '{name}'; sections: {', '.join(SECTIONS)}")
    data = cfg[name] if name in cfg and isinstance(cfg[name], Mapping) else cfg
    try:
        return SECTIONS[name].model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_explain(exc, {"": source}, _parsed()[0], prefix=(name,))) from None


def _validate(cfg: Mapping[str, Any], sources: Mapping[str, str]) -> Settings:
    from pydantic import ValidationError

    from avo_core.config.schema import Settings

    try:
        return Settings.model_validate(cfg)
    except ValidationError as exc:
        shipped, _ = _parsed()
        raise ConfigError(_explain(exc, sources, shipped, cfg=cfg)) from None


def _dotted(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _at(tree: Any, loc: tuple[Any, ...]) -> tuple[bool, Any]:
    for part in loc:
        if isinstance(part, int) and isinstance(tree, list) and -len(tree) <= part < len(tree):
            tree = tree[part]
        elif isinstance(part, str) and isinstance(tree, Mapping) and part in tree:
            tree = tree[part]
        else:
            return False, None
    return True, tree


def _source(sources: Mapping[str, str], loc: tuple[Any, ...]) -> str:
    """The file the value at ``loc`` came from: the deepest key a file or override set."""
    keys = [p for p in loc if isinstance(p, str)]
    for n in range(len(keys), 0, -1):
        hit = sources.get(".".join(keys[:n]))
        if hit is not None:
            return hit
    return sources.get("", "the configuration")


def _explain(
    exc: ValidationError,
    sources: Mapping[str, str],
    shipped: Mapping[str, Any],
    cfg: Mapping[str, Any] | None = None,
    prefix: tuple[Any, ...] = (),
) -> str:
    """One line per refused value: file, dotted key, what was expected, the default, the value."""
    from avo_core.config.types import ERROR_TYPE, Refusal

    lines = []
    for err in exc.errors(include_url=False):
        loc = prefix + tuple(err["loc"])
        ctx = err.get("ctx") or {}
        refusal = ctx.get("error")
        if err["type"] == "value_error" and isinstance(refusal, Refusal):
            loc = loc + tuple(refusal.key.replace("[", ".[").split("."))
            loc = tuple(int(p[1:-1]) if p.startswith("[") else p for p in loc if p)
            lines.append(f"{_source(sources, loc)}: '{_dotted(loc)}' {refusal.message}")
            continue
        found, default = _at(shipped, loc)
        like = f", like its default {default!r}" if found else ""
        got = f"; got {err['input']!r}"
        if err["type"] == ERROR_TYPE:
            what = f"must be {ctx['expected']}{like}{got}"
        elif err["type"] == "missing":
            what = "is missing: the schema (avo_core/config/schema.py) expects it; add it to the shipped YAML"
        elif err["type"] == "extra_forbidden":
            what = "is not in the schema (avo_core/config/schema.py): add it there, or remove the key"
        elif err["type"] in ("model_type", "model_attributes_type", "dict_type"):
            what = f"must be a mapping{like}{got}"
        elif err["type"] == "list_type":
            what = f"must be a list{like}{got}"
        elif err["type"] == "too_short":
            what = f"must be a list of {ctx.get('min_length', 1)} or more items{like}{got}"
        else:
            what = f"is refused ({err['msg']}){like}{got}"
        lines.append(f"{_source(sources, loc)}: '{_dotted(loc)}' {what}")
    return "\n".join(lines)
