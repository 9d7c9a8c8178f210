"""Multi-stage Meta-World in MJX with speed, energy and wind domains.

Of this project it imports only duskill_base (the jit helpers re-exported here).
"""

from envs.domains import DomainConfig
from envs.multistage import (
    ACTION_SIZE,
    BASE_BODIES,
    ENV_VERSION,
    OBS_SIZE,
    OBS_SLICES,
    PRIVILEGED_SIZE,
    PRIVILEGED_SLICES,
    EnvConfig,
    Layout,
    MultiStageEnv,
    SimState,
    TaskState,
    base_positions,
    default_config,
    make,
)
from envs.tasks import (
    ALL_SEQUENCES,
    DOMAINS,
    SUBTASKS,
    EnvParams,
    check_params,
    make_params,
    parse_domain,
    parse_omega,
    parse_sequence,
    sequence_name,
    stack_params,
)
from envs.wrappers import LaneTaskWrapper, lane_params, wrap_lanes
from duskill_base.xla import MJX_CPU_COMPILER_OPTIONS, in_background, jit, mjx_compiler_options

__all__ = [
    "ACTION_SIZE", "ALL_SEQUENCES", "BASE_BODIES", "DOMAINS", "DomainConfig", "ENV_VERSION",
    "EnvConfig", "EnvParams", "LaneTaskWrapper", "Layout", "MJX_CPU_COMPILER_OPTIONS",
    "MultiStageEnv", "OBS_SIZE", "OBS_SLICES", "PRIVILEGED_SIZE", "PRIVILEGED_SLICES",
    "SUBTASKS", "SimState", "TaskState", "base_positions", "check_params", "default_config",
    "in_background", "jit", "lane_params", "make", "make_params", "mjx_compiler_options",
    "parse_domain", "parse_omega", "parse_sequence", "sequence_name", "stack_params",
    "wrap_lanes",
]
