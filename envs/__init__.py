"""Multi-stage Meta-World in MJX with speed, energy and wind domains.

Of this project it imports only duskill_base; MJX programs are compiled with
:func:`duskill_base.xla.jit`.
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

__all__ = [
    "ACTION_SIZE", "ALL_SEQUENCES", "BASE_BODIES", "DOMAINS", "DomainConfig", "ENV_VERSION",
    "EnvConfig", "EnvParams", "LaneTaskWrapper", "Layout",
    "MultiStageEnv", "OBS_SIZE", "OBS_SLICES", "PRIVILEGED_SIZE", "PRIVILEGED_SLICES",
    "SUBTASKS", "SimState", "TaskState", "base_positions", "check_params", "default_config",
    "lane_params", "make", "make_params",
    "parse_domain", "parse_omega", "parse_sequence", "sequence_name", "stack_params",
    "wrap_lanes",
]
