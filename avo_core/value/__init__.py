"""Value-function ensembles: model, normalisation, J_V, checkpoints (docs/FORMULATION.md section 6)."""

from avo_core.value.cost import (
    LogOnce,
    ValueCost,
    ValueEvaluator,
    ValueUnavailable,
    trajectory_value_cost,
)
from avo_core.value.ensemble import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    ValueEnsemble,
    ValueStats,
    ensemble_from_config,
    load_checkpoint,
    load_mode_ensembles,
    resolve_checkpoint_path,
    save_checkpoint,
    select_members,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "LogOnce",
    "ValueCost",
    "ValueEnsemble",
    "ValueEvaluator",
    "ValueStats",
    "ValueUnavailable",
    "ensemble_from_config",
    "load_checkpoint",
    "load_mode_ensembles",
    "resolve_checkpoint_path",
    "save_checkpoint",
    "select_members",
    "trajectory_value_cost",
]
