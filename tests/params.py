"""The small planning problems the tests run: one place for the parameter files they write.

``tiny`` is the planner cut to a few particles and CSVTO iterations per solve (a trial takes
seconds), optionally with shorter sub-tasks; ``tiny_graph`` adds what a launched graph needs for
a test that checks the protocol rather than the plans: 0.3 s actions, the sequencer's drop abort
off (one-iteration plans can tip the screwdriver) and a wider grace before an invalid-state abort
(on a loaded 2-core machine the state stream can pause while the planner process warms up).
Each returns the YAML text of a ``--params`` file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import yaml

SUBTASKS = (("pregrasp", (0, 0, 0), 0.0), ("regrasp", (1, 0, 0), 0.0), ("turn", (1, 1, 1), -math.pi / 2))


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value
    return base


def tiny(
    particles: int = 2,
    first: int = 1,
    budgets: Sequence[str] = ("low",),
    horizons: Sequence[int] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> str:
    """``first`` warm-up iterations (pregrasp) and one online iteration per step for each budget;
    ``horizons`` (regrasp, turn and the pregrasp's, in sequence order) replace the shipped task's."""
    per_budget = {name: {"first": first, "online": 0 if name == "pregrasp" else 1} for name, _, _ in SUBTASKS}
    doc: dict[str, Any] = {
        "solver": {
            "num_particles": particles,
            "budgets": {b: {n: dict(v) for n, v in per_budget.items()} for b in budgets},
        }
    }
    if horizons is not None:
        doc["task"] = {
            "sequence": [
                {
                    "name": name,
                    "mode": list(mode),
                    "horizon": int(h),
                    "goal": {"roll": 0.0, "pitch": 0.0, "yaw_offset": yaw},
                }
                for (name, mode, yaw), h in zip(SUBTASKS, horizons, strict=True)
            ]
        }
    return yaml.safe_dump(_merge(doc, extra or {}), sort_keys=False)


def tiny_graph(particles: int = 2, first: int = 1, extra: Mapping[str, Any] | None = None) -> str:
    """``tiny`` for a launched graph: 0.3 s actions, no drop abort, 5 s invalid-state grace."""
    graph = {
        "ros": {
            "planner": {"action_duration_s": 0.3},
            "sequencer": {"abort_on_drop": False, "invalid_grace_s": 5.0},
        }
    }
    return tiny(particles, first, extra=_merge(graph, extra or {}))
