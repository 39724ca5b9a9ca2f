"""Value-function ensembles: model, normalisation, J_V, checkpoints (docs/FORMULATION.md section 6)."""

from avo_core.value.ensemble import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    ValueCost,
    ValueEnsemble,
    ValueStats,
    ensemble_from_config,
    load_checkpoint,
    load_mode_ensembles,
    resolve_checkpoint_path,
    save_checkpoint,
    trajectory_value_cost,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "ValueCost",
    "ValueEnsemble",
    "ValueStats",
    "ensemble_from_config",
    "load_checkpoint",
    "load_mode_ensembles",
    "resolve_checkpoint_path",
    "save_checkpoint",
    "trajectory_value_cost",
]
