"""The schedule of an online run (:mod:`duskill_mjx.online`): :class:`OnlineConfig` and the
static counts it gives for an agent (:func:`schedule`).

**How the paper's 3e5 env steps split** (``OnlineConfig`` defaults, ours): 50 envs per
run, so a run is 6,000 sequential env steps (600 skill decisions per env; 2 to 6
episodes of 500 to 3,000 steps each). Fewer envs would make more sequential steps (wall
time: each env step of DuSkill is a 50-step reverse diffusion); many more would leave
each env fewer than two episodes, i.e. fewer policy improvements between the episodes.
Skill level: one update per transition (SPiRL's ratio): 50 updates per iteration, 30,000
in all. Action level: 8 updates per iteration of 50 env steps (48,000 in all; one per env
step would be 300,000 sequential updates, several minutes of the GPU per program). 36
runs x 50 envs = 1,800 MJX training lanes in one program. Evaluation: ``eval_envs``
episodes per run with the deterministic policy at every chunk edge (every 50k env steps
and at 0).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

from duskill_mjx.config import is_int, is_positive_int
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.method import Method
from duskill_mjx.sac import SACConfig


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Schedule of one online run ("paper": the appendix's BC+SAC table; "ours": see the
    module docstring for why).

    Raises (from ``__post_init__``): ValueError naming the field for a non-positive count,
    or chunk_env_steps not dividing total_env_steps.
    """

    total_env_steps: int = 300_000  # paper: timestep 3e5
    num_envs: int = 50  # ours: training envs per run
    chunk_env_steps: int = 50_000  # ours: env steps between evaluations / logs / checkpoints
    updates_per_iteration: Optional[int] = None  # None: num_envs at the skill level (one
    #   update per transition, SPiRL), 8 at the action level (ours: GPU time)
    learning_starts: Optional[int] = None  # transitions before updates; None: SAC batch size
    replay_capacity: Optional[int] = None  # None: every transition of the run (no overwrite)
    eval_envs: int = 10  # ours: evaluation episodes per run at each chunk edge
    max_steps: Optional[int] = None  # episode cap; None: the env's (3000)
    warmup_steps: int = 1000  # ours: few-shot updates on the single target trajectory
    #   before online training (the paper warms up with one trajectory; no count given)
    sample_steps: Optional[int] = None  # DuSkill decoder's sampler steps in the loop; None:
    #   its config's (the full K = 50 step DDPM)
    sac: SACConfig = SACConfig()

    def __post_init__(self):
        for name in ("total_env_steps", "num_envs", "chunk_env_steps", "eval_envs"):
            v = getattr(self, name)
            if not is_positive_int(v):
                raise ValueError(f"OnlineConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("updates_per_iteration", "replay_capacity", "max_steps", "sample_steps"):
            v = getattr(self, name)
            if v is not None and not is_positive_int(v):
                raise ValueError(f"OnlineConfig.{name} must be None or an int >= 1, got {v!r}")
        for name in ("learning_starts", "warmup_steps"):
            v = getattr(self, name)
            if v is not None and (not is_int(v) or v < 0):
                raise ValueError(f"OnlineConfig.{name} must be an int >= 0, got {v!r}")
        if self.total_env_steps % self.chunk_env_steps:
            raise ValueError(f"OnlineConfig.chunk_env_steps {self.chunk_env_steps} does not "
                             f"divide total_env_steps {self.total_env_steps}")
        if not isinstance(self.sac, SACConfig):
            raise ValueError(f"OnlineConfig.sac must be a SACConfig, got {self.sac!r}")


class Schedule(NamedTuple):
    """Static counts of a run (from :func:`schedule`)."""

    env_steps_per_iteration: int  # num_envs x horizon
    iterations_per_chunk: int
    num_chunks: int
    updates_per_iteration: int
    learning_starts: int
    replay_capacity: int
    max_steps: int


def schedule(config: OnlineConfig, horizon: int, episode_length: int) -> Schedule:
    """The run's counts for an agent deciding every ``horizon`` env steps.

    Raises:
      ValueError: num_envs x horizon does not divide chunk_env_steps.
    """
    per_iter = config.num_envs * horizon
    if config.chunk_env_steps % per_iter:
        raise ValueError(f"OnlineConfig.chunk_env_steps {config.chunk_env_steps} is not a "
                         f"multiple of num_envs x horizon = {config.num_envs} x {horizon}")
    iters = config.chunk_env_steps // per_iter
    chunks = config.total_env_steps // config.chunk_env_steps
    updates = config.updates_per_iteration or (config.num_envs if horizon > 1 else 8)
    transitions = iters * chunks * config.num_envs
    starts = (config.sac.batch_size if config.learning_starts is None
              else config.learning_starts)
    return Schedule(per_iter, iters, chunks, updates, starts,
                    config.replay_capacity or transitions,
                    min(config.max_steps or episode_length, episode_length))


def warmup_config(config: OnlineConfig, method: Method) -> Optional[FewShotConfig]:
    """The online warm-up's schedule: few-shot imitation on the single target trajectory,
    at the method's few-shot learning rate and batch size (None with ``warmup_steps`` 0)."""
    if config.warmup_steps == 0:
        return None
    return FewShotConfig(steps=config.warmup_steps, batch_size=method.config.batch_size)


__all__ = ["OnlineConfig", "Schedule", "schedule", "warmup_config"]
