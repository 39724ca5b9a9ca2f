"""The task definition: a YAML file with the contact sequence, horizons, goals and weights.

``load_task(path)`` reads any task file; ``task_from_config(cfg)`` reads the ``task``
section of the loaded configuration (``avo_core/config/task.yaml`` by default). Every key
is checked: an unknown key, a mode with the wrong number of bits or a finger name that is
not a planned finger is refused with the file, the dotted key and the allowed values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

from avo_core.robots.names import PLANNED_FINGERS
from avo_core.task.modes import ContactMode


class TaskSpecError(ValueError):
    """A task file is malformed: names the file, the key and what is allowed."""


@dataclass(frozen=True)
class Goal:
    """Object goal o* = (roll, pitch, yaw_0 + yaw_offset); yaw_0 is the sub-task's start yaw (zeta)."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw_offset: float = 0.0


@dataclass(frozen=True)
class CostWeights:
    """Weights of docs/FORMULATION.md section 4; the weighted sum is multiplied by ``scale``."""

    scale: float
    goal_final: float
    goal_running: float
    upright: float
    force: float
    env_force: float
    object_delta: float
    tilt_delta: float
    dq: float
    state_to_final: float


@dataclass(frozen=True)
class LinkClearance:
    """The planner's clearance rows for the non-tip links (``constraints.link_clearance``).

    Each link is a row of spheres of ``radius`` on its axis: ``samples`` are (segment, fraction)
    pairs, segment 1-3 the finger's proximal, middle and distal link (joint k's child, from
    joint k towards joint k + 1; the distal one along its solid, ``scene.hand.links``), the
    fraction along it. Every sphere of every planned finger keeps ``distance`` (m) from the
    screwdriver; for each pair in ``finger_pairs``, the two fingers' spheres of the same sample,
    and their tip spheres, keep ``distance`` from each other.
    """

    distance: float
    radius: float
    samples: tuple[tuple[int, float], ...]
    finger_pairs: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class ConstraintParams:
    pyramid_sides: int
    pivot_mu_factor: float
    min_normal_force: Mapping[str, float]
    avoid_contact_distance: float
    cap_finger: str | None
    cap_region_radius: float
    force_bound: float
    dq_bound: float
    joint_limit_margin: float
    gravity: float
    max_object_step: float | None = None
    link_clearance: LinkClearance | None = None


@dataclass(frozen=True)
class InitParams:
    dq_std: float
    force_std: float
    force_scale: Mapping[str, float]


@dataclass(frozen=True)
class SubTask:
    name: str
    mode: ContactMode
    horizon: int
    goal: Goal
    costs: CostWeights


@dataclass(frozen=True)
class TaskSpec:
    name: str
    fingers: tuple[str, ...]
    sequence: tuple[SubTask, ...]
    constraints: ConstraintParams
    init: InitParams
    costs: CostWeights
    source: str

    def subtask(self, name: str) -> SubTask:
        for sub in self.sequence:
            if sub.name == name:
                return sub
        raise ValueError(
            f"{self.source}: no sub-task '{name}'; the sequence has: {', '.join(self.subtask_names)}"
        )

    @property
    def subtask_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sequence)


class _Reader:
    """Checks one YAML mapping and reports errors as ``<source>: '<key>': ...``."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> TaskSpecError:
        return TaskSpecError(f"{self.source}: '{key}' {message}")

    def mapping(self, value: Any, key: str, allowed: Sequence[str], required: Sequence[str]) -> Mapping:
        if not isinstance(value, Mapping):
            raise self.fail(key, f"must be a mapping with keys {', '.join(allowed)}; got {value!r}")
        for k in value:
            if k not in allowed:
                where = f"{key}.{k}" if key else str(k)
                raise TaskSpecError(
                    f"{self.source}: unknown key '{where}'; allowed here: {', '.join(allowed)}"
                )
        missing = [k for k in required if k not in value]
        if missing:
            raise self.fail(key or "(top level)", f"is missing key(s) {', '.join(missing)}")
        return value

    def number(self, value: Any, key: str, minimum: float | None = None, strict: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            raise self.fail(key, f"must be a finite number, got {value!r}")
        v = float(value)
        if minimum is not None and (v < minimum or (strict and v == minimum)):
            raise self.fail(key, f"must be {'>' if strict else '>='} {minimum}, got {v}")
        return v

    def integer(self, value: Any, key: str, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.fail(key, f"must be an integer >= {minimum}, got {value!r}")
        return int(value)

    def finger(self, value: Any, key: str, fingers: Sequence[str]) -> str:
        if value not in fingers:
            raise self.fail(
                key, f"names finger {value!r}, which is not one of the task's fingers: {', '.join(fingers)}"
            )
        return str(value)

    def per_finger(self, value: Any, key: str, fingers: Sequence[str], minimum: float) -> dict[str, float]:
        if not isinstance(value, Mapping):
            raise self.fail(key, f"must map each finger ({', '.join(fingers)}) to a number; got {value!r}")
        for k in value:
            if k not in fingers:
                raise TaskSpecError(
                    f"{self.source}: unknown finger '{key}.{k}'; allowed fingers: {', '.join(fingers)}"
                )
        missing = [f for f in fingers if f not in value]
        if missing:
            raise self.fail(key, f"is missing finger(s) {', '.join(missing)}")
        return {f: self.number(value[f], f"{key}.{f}", minimum) for f in fingers}


_LINK_CLEARANCE_KEYS = ("enabled", "distance", "radius", "samples", "finger_pairs")
# Fingers a finger pair may name: the planned ones, and the held ring finger beside the middle.
_PAIR_FINGERS = (*PLANNED_FINGERS, "ring")


def _link_clearance(r: _Reader, value: Any, key: str) -> LinkClearance | None:
    m = r.mapping(value, key, _LINK_CLEARANCE_KEYS, _LINK_CLEARANCE_KEYS)
    if not isinstance(m["enabled"], bool):
        raise r.fail(f"{key}.enabled", f"must be true or false, got {m['enabled']!r}")
    distance = r.number(m["distance"], f"{key}.distance", 0.0)
    radius = r.number(m["radius"], f"{key}.radius", 0.0, strict=True)
    samples = m["samples"]
    if not isinstance(samples, list) or not samples:
        raise r.fail(f"{key}.samples", "must be a non-empty list of [segment 1-3, fraction 0-1] pairs")
    out: list[tuple[int, float]] = []
    for i, item in enumerate(samples):
        where = f"{key}.samples[{i}]"
        if not (isinstance(item, list) and len(item) == 2):
            raise r.fail(where, f"must be a pair [segment 1-3, fraction 0-1], got {item!r}")
        seg = r.integer(item[0], f"{where}[0]", 1)
        if seg > 3:
            raise r.fail(f"{where}[0]", f"is segment {seg}; a finger has segments 1 (proximal) to 3 (distal)")
        frac = r.number(item[1], f"{where}[1]", 0.0)
        if frac > 1.0:
            raise r.fail(f"{where}[1]", f"is a fraction of the segment, in [0, 1]; got {frac}")
        out.append((seg, frac))
    pairs = m["finger_pairs"]
    if not isinstance(pairs, list):
        raise r.fail(f"{key}.finger_pairs", f"must be a list of [finger, finger] pairs, got {pairs!r}")
    out_pairs: list[tuple[str, str]] = []
    for i, pair in enumerate(pairs):
        where = f"{key}.finger_pairs[{i}]"
        if not (isinstance(pair, list) and len(pair) == 2 and pair[0] != pair[1]):
            raise r.fail(where, f"must name two different fingers, got {pair!r}")
        for f in pair:
            if f not in _PAIR_FINGERS:
                raise r.fail(where, f"names {f!r}; allowed: {', '.join(_PAIR_FINGERS)}")
        if not any(f in PLANNED_FINGERS for f in pair):
            raise r.fail(where, "must include a planned finger (two held fingers cannot move apart)")
        out_pairs.append((str(pair[0]), str(pair[1])))
    if not m["enabled"]:
        return None
    return LinkClearance(distance, radius, tuple(out), tuple(out_pairs))


_COST_KEYS = tuple(f.name for f in fields(CostWeights))
_CONSTRAINT_KEYS = tuple(f.name for f in fields(ConstraintParams))
_INIT_KEYS = tuple(f.name for f in fields(InitParams))
_GOAL_KEYS = tuple(f.name for f in fields(Goal))
_TOP_KEYS = ("name", "fingers", "sequence", "constraints", "init", "costs")
_SUB_KEYS = ("name", "mode", "horizon", "goal", "costs")


def _costs(r: _Reader, value: Any, key: str, base: CostWeights | None) -> CostWeights:
    required = () if base is not None else _COST_KEYS
    m = r.mapping(value, key, _COST_KEYS, required)
    merged = {k: getattr(base, k) for k in _COST_KEYS} if base is not None else {}
    for k, v in m.items():
        merged[k] = r.number(v, f"{key}.{k}", 0.0)
    return CostWeights(**merged)


def task_from_dict(data: Any, source: str = "<task>") -> TaskSpec:
    """Validate a parsed task mapping; ``source`` names the file in error messages."""
    r = _Reader(source)
    top = r.mapping(data, "", _TOP_KEYS, _TOP_KEYS)
    name = top["name"]
    if not isinstance(name, str) or not name:
        raise r.fail("name", f"must be a non-empty string, got {name!r}")

    raw_fingers = top["fingers"]
    if not isinstance(raw_fingers, list) or not raw_fingers:
        raise r.fail("fingers", f"must be a non-empty list of finger names from {', '.join(PLANNED_FINGERS)}")
    for i, f in enumerate(raw_fingers):
        if f not in PLANNED_FINGERS:
            raise r.fail(
                f"fingers[{i}]", f"is {f!r}, not a planned finger; allowed: {', '.join(PLANNED_FINGERS)}"
            )
    if len(set(raw_fingers)) != len(raw_fingers):
        raise r.fail("fingers", f"lists a finger twice: {raw_fingers}")
    fingers = tuple(str(f) for f in raw_fingers)

    costs = _costs(r, top["costs"], "costs", None)

    if isinstance(top["constraints"], Mapping) and "friction_mu" in top["constraints"]:
        raise r.fail(
            "constraints.friction_mu",
            "is no longer a task setting: the planner's friction coefficient is the object's, "
            "scene.friction.fingertip_object, the one the simulator uses; remove it here and set that "
            "key in a --params file to change it",
        )
    c = r.mapping(top["constraints"], "constraints", _CONSTRAINT_KEYS, _CONSTRAINT_KEYS)
    cap = c["cap_finger"]
    constraints = ConstraintParams(
        pyramid_sides=r.integer(c["pyramid_sides"], "constraints.pyramid_sides", 3),
        pivot_mu_factor=r.number(c["pivot_mu_factor"], "constraints.pivot_mu_factor", 0.0, strict=True),
        min_normal_force=r.per_finger(c["min_normal_force"], "constraints.min_normal_force", fingers, 0.0),
        avoid_contact_distance=r.number(
            c["avoid_contact_distance"], "constraints.avoid_contact_distance", 0.0
        ),
        cap_finger=None if cap is None else r.finger(cap, "constraints.cap_finger", fingers),
        cap_region_radius=r.number(c["cap_region_radius"], "constraints.cap_region_radius", 0.0, strict=True),
        force_bound=r.number(c["force_bound"], "constraints.force_bound", 0.0, strict=True),
        dq_bound=r.number(c["dq_bound"], "constraints.dq_bound", 0.0, strict=True),
        joint_limit_margin=r.number(c["joint_limit_margin"], "constraints.joint_limit_margin", 0.0),
        gravity=r.number(c["gravity"], "constraints.gravity", 0.0),
        max_object_step=None
        if c["max_object_step"] is None
        else r.number(c["max_object_step"], "constraints.max_object_step", 0.0, strict=True),
        link_clearance=_link_clearance(r, c["link_clearance"], "constraints.link_clearance"),
    )

    ini = r.mapping(top["init"], "init", _INIT_KEYS, _INIT_KEYS)
    init = InitParams(
        dq_std=r.number(ini["dq_std"], "init.dq_std", 0.0),
        force_std=r.number(ini["force_std"], "init.force_std", 0.0),
        force_scale=r.per_finger(ini["force_scale"], "init.force_scale", fingers, 0.0),
    )

    seq = top["sequence"]
    if not isinstance(seq, list) or not seq:
        raise r.fail("sequence", "must be a non-empty list of sub-tasks (name, mode, horizon, goal)")
    subtasks: list[SubTask] = []
    for k, item in enumerate(seq):
        key = f"sequence[{k}]"
        s = r.mapping(item, key, _SUB_KEYS, ("name", "mode", "horizon", "goal"))
        sname = s["name"]
        if not isinstance(sname, str) or not sname:
            raise r.fail(f"{key}.name", f"must be a non-empty string, got {sname!r}")
        if sname in (t.name for t in subtasks):
            raise r.fail(f"{key}.name", f"repeats sub-task name '{sname}'")
        mode = s["mode"]
        if not isinstance(mode, list) or len(mode) != len(fingers):
            n = len(mode) if isinstance(mode, list) else "not a list"
            raise r.fail(
                f"{key}.mode",
                f"must be a list of {len(fingers)} bits, one per finger ({', '.join(fingers)}); "
                f"got {mode!r} ({n})",
            )
        if any(isinstance(b, bool) or b not in (0, 1) for b in mode):
            raise r.fail(f"{key}.mode", f"bits must be 0 or 1; got {mode!r}")
        g = r.mapping(s["goal"], f"{key}.goal", _GOAL_KEYS, ())
        goal = Goal(**{gk: r.number(gv, f"{key}.goal.{gk}") for gk, gv in g.items()})
        sub_costs = _costs(r, s["costs"], f"{key}.costs", costs) if "costs" in s else costs
        subtasks.append(
            SubTask(
                name=sname,
                mode=ContactMode(tuple(int(b) for b in mode), fingers),
                horizon=r.integer(s["horizon"], f"{key}.horizon", 1),
                goal=goal,
                costs=sub_costs,
            )
        )
    return TaskSpec(
        name=name,
        fingers=fingers,
        sequence=tuple(subtasks),
        constraints=constraints,
        init=init,
        costs=costs,
        source=source,
    )


def load_task(path: str | Path) -> TaskSpec:
    """Read and validate a task YAML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TaskSpecError(f"{p}: task file not found") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise TaskSpecError(f"{p}: not valid YAML: {exc}") from None
    return task_from_dict(data, str(p))


def task_from_config(cfg: Mapping[str, Any]) -> TaskSpec:
    """The task of a loaded configuration (``cfg["task"]``, from ``avo_core/config/task.yaml``)."""
    if "task" not in cfg:
        raise TaskSpecError(f"configuration has no 'task' section; sections: {', '.join(map(str, cfg))}")
    return task_from_dict(
        cfg["task"], "config section 'task' (avo_core/config/task.yaml, with any --params overrides)"
    )
