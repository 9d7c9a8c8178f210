"""Batched evaluation of a skill policy in the MJX environment (Table 1's protocol).

Every h env steps the high-level policy picks (z_rho, z_sigma) from the current state;
at every step the frozen guided diffusion decoder turns (s_t, z_rho, z_sigma) into the
action. Lanes run as in :mod:`experts.generate` (vmap on a GPU, one at a time on a
CPU) and the loop stops once every lane's episode is over.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import DuSkill
from duskill_mjx.fewshot import FewShot
from envs import MultiStageEnv
from envs.tasks import EnvParams
from experts.generate import map_lanes, step_unless_done


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    max_steps: Optional[int] = None  # None: the env's episode length
    chunk: int = 50  # env steps per scan chunk between "all done?" checks
    lanes_per_call: Optional[int] = None  # lax.map batch; None: all (GPU) or 1 (CPU)
    sample_steps: Optional[int] = None  # decoder steps; None: DuSkillConfig's (full K)

    def __post_init__(self):
        if self.chunk < 1:
            raise ValueError(f"EvalConfig.chunk must be >= 1, got {self.chunk}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"EvalConfig.max_steps must be >= 1, got {self.max_steps}")


def make_evaluator(env: MultiStageEnv, model: DuSkill, fewshot: FewShot,
                   config: DuSkillConfig, eval_config: EvalConfig = EvalConfig()):
    """Returns jitted ``evaluate(skill_params, policy_params, keys (B, 2), params (B lanes))``
    -> final ``TaskState`` per lane (``completed.sum(-1)`` is the achieved reward)."""
    if config.obs_size != env.observation_size or config.action_size != env.action_size:
        raise ValueError(f"model sizes (obs {config.obs_size}, action {config.action_size}) do "
                         f"not match the env ({env.observation_size}, {env.action_size})")
    max_steps = eval_config.max_steps or env.episode_length
    chunk = min(eval_config.chunk, max_steps)
    h = config.horizon

    def one_lane(skill, policy, key, params):
        k_reset, key = jax.random.split(key)
        s0 = env.reset_with_params(k_reset, params)
        z0 = jnp.zeros(config.latent_rho), jnp.zeros(config.latent_sigma)

        def step(carry, _):
            s, (z_rho, z_sigma), key = carry
            key, k_pi, k_dec = jax.random.split(key, 3)
            t = s.pipeline_state.task.t
            new_rho, new_sigma = fewshot.act_latents(policy, skill, s.obs[None], k_pi)
            pick = (t % h) == 0
            z_rho = jnp.where(pick, new_rho[0], z_rho)
            z_sigma = jnp.where(pick, new_sigma[0], z_sigma)
            a = model.decode(skill, s.obs[None], z_rho[None], z_sigma[None], k_dec,
                             steps=eval_config.sample_steps)[0]
            return (step_unless_done(env, s, a), (z_rho, z_sigma), key), None

        def cond(carry):
            s = carry[0]
            return (s.done == 0) & (s.pipeline_state.task.t < max_steps)

        def body(carry):
            return jax.lax.scan(step, carry, None, length=chunk)[0]

        s, _, _ = jax.lax.while_loop(cond, body, (s0, z0, key))
        return s.pipeline_state.task

    @jax.jit
    def evaluate(skill_params, policy_params, keys: jax.Array, params: EnvParams):
        return map_lanes(lambda key, p: one_lane(skill_params, policy_params, key, p),
                         (keys, params), eval_config.lanes_per_call)

    return evaluate
