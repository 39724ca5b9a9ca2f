"""B independent screwdriver worlds in one process, stepped together.

Each world is its own pybullet client (:class:`~sim_bridge.env.ScrewdriverEnv` passes
``physicsClientId`` on every call: docs/SIMULATION.md section 2, trap 9), so world ``b``
evolves exactly as a lone ``ScrewdriverEnv`` would with the same seed and actions. pybullet has no batched
stepping: the worlds are stepped one after the other; run several processes (or the data
collector's workers) to use more cores.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge.env import Observation, ScrewdriverEnv


@dataclass
class BatchedObservation:
    """Every :class:`Observation` field stacked over worlds: ``q`` (B, 16), ``dropped`` (B,) bool,
    ``t`` (B,), ``fingertip_pos`` (B, 4, 3), ... Attribute and key access, like Observation."""

    fields: dict[str, np.ndarray]

    def __getattr__(self, key: str) -> np.ndarray:
        try:
            return self.__dict__["fields"][key]
        except KeyError:
            raise AttributeError(f"BatchedObservation has no field '{key}'") from None

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.fields:
            raise KeyError(f"BatchedObservation has no field '{key}'; fields: {', '.join(self.fields)}")
        return self.fields[key]

    def keys(self) -> tuple[str, ...]:
        return tuple(self.fields)

    def __len__(self) -> int:
        return len(self.fields["t"])

    def world(self, b: int) -> Observation:
        """World ``b``'s observation."""
        vals: dict[str, Any] = {k: v[b] for k, v in self.fields.items()}
        for k in ("t", "cap_angle", "tilt", "max_tilt", "max_link_penetration"):
            vals[k] = float(vals[k])
        vals["max_link_penetration_link"] = str(vals["max_link_penetration_link"])
        vals["dropped"] = bool(vals["dropped"])
        return Observation(**vals)

    @classmethod
    def stack(cls, obs: Sequence[Observation]) -> BatchedObservation:
        return cls({k: np.stack([np.asarray(o[k]) for o in obs]) for k in Observation.keys()})


class BatchedScrewdriverEnv:
    """``BatchedScrewdriverEnv(cfg, B)``; ``reset(seeds)`` with B seeds; ``step(q_targets (B, 16))``."""

    def __init__(self, cfg: dict[str, Any], num_worlds: int) -> None:
        if int(num_worlds) < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.envs: list[ScrewdriverEnv] = []
        try:
            for _ in range(int(num_worlds)):
                self.envs.append(ScrewdriverEnv(cfg))
        except Exception:
            self.close()
            raise

    @property
    def num_worlds(self) -> int:
        return len(self.envs)

    def reset(self, seeds: Sequence[int] | np.ndarray) -> BatchedObservation:
        seeds = list(np.asarray(seeds, dtype=np.int64).reshape(-1))
        if len(seeds) != self.num_worlds:
            raise ValueError(f"reset got {len(seeds)} seeds for {self.num_worlds} worlds")
        return BatchedObservation.stack([e.reset(seed=int(s)) for e, s in zip(self.envs, seeds, strict=True)])

    def step(self, q_targets: np.ndarray) -> BatchedObservation:
        """One action in every world: ``q_targets`` (B, 16); all are validated before any world moves."""
        q = np.asarray(q_targets, dtype=float)
        if q.shape != (self.num_worlds, 16):
            raise ValueError(f"q_targets has shape {q.shape}, expected ({self.num_worlds}, 16)")
        checked = []
        for b, e in enumerate(self.envs):
            try:
                checked.append(e.check_target(q[b]))
            except ValueError as exc:
                raise ValueError(f"world {b}: {exc}") from None
        return BatchedObservation.stack([e.step(t) for e, t in zip(self.envs, checked, strict=True)])

    def observe(self) -> BatchedObservation:
        return BatchedObservation.stack([e.observe() for e in self.envs])

    def object_joint_angles(self) -> np.ndarray:
        """Pivot joint angles (B, 3) of every world."""
        return np.stack([e.object_joint_angles() for e in self.envs])

    def close(self) -> None:
        for e in self.envs:
            e.close()

    def __enter__(self) -> BatchedScrewdriverEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
