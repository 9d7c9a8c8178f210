"""Few-shot imitation: fine-tune the high-level policy through the frozen decoder.

The policy pi(z_rho, z_sigma | s_t) = pi_rho(z_rho | s_t) pi_sigma(z_sigma | z_rho) has
the priors' architecture and starts from their parameters (paper, "Downstream Policy
Learning"). Its loss is L_rec of the paper: the guided decoder's noise-prediction error
on the target's actions, with (z_rho, z_sigma) drawn from the policy at the window's
first state (reparameterized, so the gradient reaches the policy). The skill model's
parameters are an argument that is never updated and sits behind ``stop_gradient``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from duskill_mjx import diffusion
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import DuSkill, make_duskill

Params = Any


class FewShot(NamedTuple):
    """Pure functions of few-shot imitation (see :func:`make_fewshot`)."""

    init_policy: Any
    init_opt_state: Any
    act_latents: Any
    loss: Any
    update: Any


def make_fewshot(config: DuSkillConfig, model: Optional[DuSkill] = None,
                 lr: Optional[float] = None) -> FewShot:
    """Few-shot imitation for a pretrained DuSkill.

    Returns a FewShot of:
      init_policy(skill_params) -> policy_params: {"pi_rho", "pi_sigma"} copied from the
        priors.
      init_opt_state(policy_params) -> Adam(lr, default config.lr) state.
      act_latents(policy_params, skill_params, s_t (B, S), key) -> (z_rho (B, Zr),
        z_sigma (B, Zs)): the policy's skill choice.
      loss(policy_params, skill_params, window, key) -> (L_rec, metrics).
      update(policy_params, opt_state, skill_params, window, key) ->
        (policy_params, opt_state, metrics). skill_params is read, never changed.
    """
    model = make_duskill(config) if model is None else model
    tx = optax.adam(config.lr if lr is None else lr)

    def init_policy(skill_params: Params) -> Params:
        return {"pi_rho": skill_params["prior_rho"], "pi_sigma": skill_params["prior_sigma"]}

    def _as_prior(policy_params, skill_params):
        frozen = jax.lax.stop_gradient(skill_params)
        return {**frozen, "prior_rho": policy_params["pi_rho"],
                "prior_sigma": policy_params["pi_sigma"]}

    def act_latents(policy_params, skill_params, s_t, key):
        z = model.prior(_as_prior(policy_params, skill_params), s_t, key)
        return z.z_rho, z.z_sigma

    def loss(policy_params, skill_params, window, key):
        k_pi, k_rec = jax.random.split(key)
        params = _as_prior(policy_params, skill_params)
        obs, actions = window.obs, window.actions  # (B, h, S), (B, h, A)
        z = model.prior(params, obs[..., 0, :], k_pi)
        steps = obs.shape[:-1]
        z_rho = jnp.broadcast_to(z.z_rho[..., None, :], steps + z.z_rho.shape[-1:])
        z_sigma = jnp.broadcast_to(z.z_sigma[..., None, :], steps + z.z_sigma.shape[-1:])

        def eps_fn(x_k, k):
            return model.eps(params, x_k, k, obs, z_rho, z_sigma)[0]

        err = diffusion.noise_prediction_loss(eps_fn, model.schedule, actions, k_rec)  # (B, h)
        rec = jnp.mean(jnp.sum(err, axis=-1))
        return rec, {"rec": rec, "pi_rho_std": jnp.mean(jnp.exp(z.p_rho.log_std))}

    def update(policy_params, opt_state, skill_params, window, key):
        (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(
            policy_params, skill_params, window, key)
        updates, opt_state = tx.update(grads, opt_state, policy_params)
        return optax.apply_updates(policy_params, updates), opt_state, metrics

    return FewShot(init_policy, tx.init, act_latents, loss, update)
