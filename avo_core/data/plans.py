"""Each planner step's best plan, stored compactly for the diffusion baseline's augmentation.

With ``value.collect.store_plans`` a shard holds, for every receding-horizon sub-task ``s``
(more than one executed action: the regrasp and the turn; the pregrasp's single solve is not
stored, the diffusion model does not model it), one array ``<s>/plan``, int16 (B, P, 27): the
best plan of every planner step ``k = 0..A-1`` (its ``H - k`` knots: knot ``j`` is the state
after action ``k + j``), packed one step after the other, ``P = sum_k (H - k)`` rows (78 at
A = H = 12), and of each knot the 27 columns the diffusion model uses: the state (15: joints
and object XYZ Euler angles, rad; ``KnotLayout.state``) and the joint step (12, rad;
``KnotLayout.dq``). The contact forces of the knot vector are not stored.

Encoding ``fixed-point-int16`` version 1 (the shard's ``meta["plans"]``: encoding, version,
resolution ``r`` rad, ``value.collect.plan_resolution``): every value is rounded to a multiple
of ``r`` and stored as a count of ``r``. With ``Q(v) = round(v / r)``, knot ``j`` of step ``k``:

    dq columns (15:27)      Q(dq_j)
    object columns (12:15)  Q(o_j) - Q(o_{j-1})
    joint columns (0:12)    Q(q_j) - Q(q_{j-1}) - Q(dq_j)

with ``x_{-1} = <s>/states[:, k]``, the measured state the step planned from (the shard holds it
exactly): each knot's change on the rounded grid, and for the joints what the change leaves of
the commanded step (the compliance offset, smaller than either in the turn: this saves 7 % of the
bytes). Decoding adds the counts up from ``Q(<s>/states[:, k])`` in integers, so every decoded
value is within ``r / 2`` of the planner's and no error accumulates along the knots. A plan with
a non-finite value or a count beyond the int16 range (32767 r: 8 rad at r = 2^-12) is stored as
-32768 in all its rows and decodes to NaN.

Shards written before this encoding (``<s>/planned`` (B, A, H + 1, 15) and ``<s>/plan_knots``
(B, A, H, nv) float32) are still read, into the same (B, A, H, 27) form.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from avo_core.data.dataset import DatasetError, Shard

PLAN_ENCODING = "fixed-point-int16"
PLAN_VERSION = 1
STATE_DIM = 15
PLAN_COLUMNS = 27  # KnotLayout.state (15) + KnotLayout.dq (12)
_JOINTS = 12  # KnotLayout.q: the state's joint columns, one per dq column
INVALID = int(np.iinfo(np.int16).min)
_LIMIT = int(np.iinfo(np.int16).max)
LEGACY_ARRAYS = ("planned", "plan_knots")


def plan_key(subtask: str) -> str:
    return f"{subtask}/plan"


def plan_arrays(subtask: str) -> list[str]:
    """Every plan array name a shard may hold for ``subtask`` (this encoding's and the older one's)."""
    return [plan_key(subtask), *(f"{subtask}/{k}" for k in LEGACY_ARRAYS)]


def plan_rows(actions: int, horizon: int) -> int:
    """P = sum_{k < actions} (horizon - k): the packed rows of one sub-task's plans."""
    return sum(int(horizon) - k for k in range(int(actions)))


def plan_meta(resolution: float) -> dict[str, Any]:
    """The shard metadata entry ``plans`` of this encoding."""
    r = float(resolution)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"the plan resolution must be a positive number of radians, got {resolution!r}")
    return {"encoding": PLAN_ENCODING, "version": PLAN_VERSION, "resolution": r}


def encode_plans(states: np.ndarray, plans: Sequence[np.ndarray], resolution: float) -> np.ndarray:
    """states (B, A + 1, 15) executed, plans[k] (B, H - k, nv >= 27) best plan of step k
    -> int16 (B, P, 27), the layout of the module docstring."""
    r = plan_meta(resolution)["resolution"]
    horizon = int(plans[0].shape[1])
    if states.shape[1] != len(plans) + 1 or states.shape[2] != STATE_DIM:
        raise ValueError(
            f"encode_plans: states {states.shape} do not match {len(plans)} plans (expected (B, "
            f"{len(plans) + 1}, {STATE_DIM}))"
        )
    blocks: list[np.ndarray] = []
    with np.errstate(invalid="ignore", over="ignore"):
        for k, plan in enumerate(plans):
            if plan.shape[1] != horizon - k or plan.shape[2] < PLAN_COLUMNS:
                raise ValueError(
                    f"encode_plans: step {k}'s plan is {plan.shape}; "
                    f"expected (B, {horizon - k}, >= {PLAN_COLUMNS})"
                )
            x = np.asarray(plan[..., :PLAN_COLUMNS], dtype=np.float64)
            grid = np.rint(x / r)
            start = np.rint(np.asarray(states[:, k], dtype=np.float64) / r)
            before = np.concatenate([start[:, None], grid[:, :-1, :STATE_DIM]], axis=1)
            counts = np.concatenate([grid[..., :STATE_DIM] - before, grid[..., STATE_DIM:]], axis=-1)
            counts[..., :_JOINTS] -= grid[..., STATE_DIM:]
            ok = (np.abs(counts) <= _LIMIT).all(axis=(1, 2))  # False for NaN and inf too
            counts[~ok] = INVALID
            blocks.append(counts.astype(np.int16))
    return np.concatenate(blocks, axis=1)


def decode_plans(states: np.ndarray, packed: np.ndarray, horizon: int, resolution: float) -> np.ndarray:
    """Inverse of :func:`encode_plans`: -> (B, A, H, 27) float64, step k's plan in its first H - k
    rows, NaN after them and for a plan stored as invalid."""
    r = plan_meta(resolution)["resolution"]
    b, a1, _ = states.shape
    actions = a1 - 1
    if not 0 < actions <= int(horizon):
        raise ValueError(f"{actions} executed steps do not fit a horizon of {horizon} knots")
    rows = plan_rows(actions, horizon)
    if packed.shape != (b, rows, PLAN_COLUMNS):
        raise ValueError(
            f"the packed plans are {packed.shape}; expected (B={b}, {rows}, {PLAN_COLUMNS}) for {actions} "
            f"steps of horizon {horizon}"
        )
    out = np.full((b, actions, int(horizon), PLAN_COLUMNS), np.nan)
    row = 0
    for k in range(actions):
        n = int(horizon) - k
        block = packed[:, row : row + n].astype(np.int64)
        row += n
        bad = (block == INVALID).any(axis=(1, 2))
        start = np.rint(np.asarray(states[:, k], dtype=np.float64) / r)
        change = block[..., :STATE_DIM].copy()
        change[..., :_JOINTS] += block[..., STATE_DIM:]
        grid = start[:, None] + np.cumsum(change, axis=1)
        x = np.concatenate([grid, block[..., STATE_DIM:]], axis=-1) * r
        x[bad] = np.nan
        out[:, k, :n] = x
    return out


def read_plans(shard: Shard, subtask: str) -> np.ndarray | None:
    """The stored best plans of ``subtask`` in a shard as (B, A, H, 27) float64 (the layout of
    :func:`decode_plans`), or None when the shard has none. ``shard`` must hold
    ``<subtask>/states`` and whichever of :func:`plan_arrays` the file has.

    Raises DatasetError naming the shard and the array when one is malformed, half of the older
    pair is missing, or the encoding is of another version.
    """
    a = shard.arrays
    key = plan_key(subtask)
    legacy = [f"{subtask}/{k}" for k in LEGACY_ARRAYS]
    if key not in a and not any(k in a for k in legacy):
        stored = [m for m in shard.meta.get("subtasks", []) if m.get("name") == subtask]
        if "plans" in shard.meta and stored and int(stored[0].get("actions", 0)) > 1:
            raise DatasetError(
                f"{shard.path}: its metadata says plans were stored, but it has no '{key}'; "
                "delete the shard and rerun the same `avo collect` command to redo it"
            )
        return None
    states_key = f"{subtask}/states"
    if states_key not in a:
        raise DatasetError(f"{shard.path}: '{states_key}' is needed to read the plans and was not loaded")
    states = a[states_key]
    if states.ndim != 3 or states.shape[-1] != STATE_DIM:
        raise DatasetError(
            f"{shard.path}: '{states_key}' is {states.shape}; expected (B, A + 1, {STATE_DIM})"
        )
    fix = "delete the shard and rerun the same `avo collect` command to redo it"
    if key in a:
        return _read_encoded(shard, subtask, states, fix)
    missing = [k for k in legacy if k not in a]
    if missing:
        have = next(k for k in legacy if k in a)
        raise DatasetError(
            f"{shard.path}: has '{have}' but not '{missing[0]}' (a plan is stored as both); {fix}"
        )
    planned, knots = a[legacy[0]], a[legacy[1]]
    b, a1, _ = states.shape
    actions = a1 - 1
    if planned.ndim != 4 or planned.shape[:2] != (b, actions) or planned.shape[-1] != STATE_DIM:
        raise DatasetError(
            f"{shard.path}: '{legacy[0]}' is {planned.shape}; expected (B={b}, {actions}, H + 1, {STATE_DIM})"
        )
    horizon = planned.shape[2] - 1
    if knots.ndim != 4 or knots.shape[:3] != (b, actions, horizon) or knots.shape[-1] < PLAN_COLUMNS:
        raise DatasetError(
            f"{shard.path}: '{legacy[1]}' is {knots.shape}; "
            f"expected (B={b}, {actions}, {horizon}, >= {PLAN_COLUMNS})"
        )
    out = np.full((b, actions, horizon, PLAN_COLUMNS), np.nan)
    for k in range(actions):
        n = horizon - k
        out[:, k, :n, :STATE_DIM] = planned[:, k, k + 1 :]
        out[:, k, :n, STATE_DIM:] = knots[:, k, :n, STATE_DIM:PLAN_COLUMNS]
    return out


def _read_encoded(shard: Shard, subtask: str, states: np.ndarray, fix: str) -> np.ndarray:
    key = plan_key(subtask)
    info = shard.meta.get("plans")
    if not isinstance(info, dict):
        raise DatasetError(
            f"{shard.path}: has '{key}' but its metadata has no 'plans' entry (encoding, version, "
            f"resolution); {fix}"
        )
    if info.get("encoding") != PLAN_ENCODING or info.get("version") != PLAN_VERSION:
        raise DatasetError(
            f"{shard.path}: '{key}' is in plan encoding {info.get('encoding')!r} version "
            f"{info.get('version')!r}; this code reads {PLAN_ENCODING!r} version {PLAN_VERSION}: read it "
            f"with the avo version that wrote it (meta worker.code_version), or {fix}"
        )
    resolution = info.get("resolution")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, float)) or not resolution > 0:
        raise DatasetError(
            f"{shard.path}: the plans' resolution is {resolution!r}; expected a positive number (rad); {fix}"
        )
    horizons = [s.get("horizon") for s in shard.meta.get("subtasks", []) if s.get("name") == subtask]
    if len(horizons) != 1 or not isinstance(horizons[0], int):
        raise DatasetError(f"{shard.path}: its metadata gives no horizon for sub-task '{subtask}'; {fix}")
    packed = shard.arrays[key]
    if packed.dtype != np.int16:
        raise DatasetError(
            f"{shard.path}: '{key}' is {packed.dtype}; expected int16 ({PLAN_ENCODING}); {fix}"
        )
    try:
        return decode_plans(states, packed, horizons[0], float(resolution))
    except ValueError as exc:
        raise DatasetError(f"{shard.path}: '{key}': {exc}; {fix}") from None
