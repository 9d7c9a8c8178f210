"""Multi-stage Meta-World in MJX with speed, energy and wind domains.

Imports nothing else of this project.
"""

from envs.domains import DomainConfig
from envs.multistage import (
    ACTION_SIZE,
    ENV_VERSION,
    OBS_SIZE,
    OBS_SLICES,
    EnvConfig,
    Layout,
    MultiStageEnv,
    SimState,
    TaskState,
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
from envs.xla_options import MJX_CPU_COMPILER_OPTIONS, jit, mjx_compiler_options

__all__ = [
    "ACTION_SIZE", "ALL_SEQUENCES", "DOMAINS", "DomainConfig", "ENV_VERSION", "EnvConfig",
    "EnvParams", "Layout", "MJX_CPU_COMPILER_OPTIONS", "MultiStageEnv", "OBS_SIZE",
    "OBS_SLICES", "SUBTASKS", "SimState", "TaskState", "check_params", "default_config", "jit",
    "make", "make_params", "mjx_compiler_options", "parse_domain", "parse_omega",
    "parse_sequence", "sequence_name", "stack_params",
]
