"""The methods of the experiments: defined in :mod:`avo_core.methods` (one home for the
offline runner and the ROS planner); re-exported here for the experiment code."""

from avo_core.methods import (
    DIFFUSION_METHODS,
    STATE_COLUMNS,
    VALUE_METHODS,
    avo_method,
    diffusion_to_contact_method,
    diffusion_to_method,
    hybrid_method,
    load_value_functions,
    single_vf_method,
    value_cost_factory,
)
from avo_core.value import select_members

__all__ = [
    "DIFFUSION_METHODS",
    "STATE_COLUMNS",
    "VALUE_METHODS",
    "avo_method",
    "diffusion_to_contact_method",
    "diffusion_to_method",
    "hybrid_method",
    "load_value_functions",
    "select_members",
    "single_vf_method",
    "value_cost_factory",
]
