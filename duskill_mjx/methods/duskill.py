"""DuSkill as a :class:`duskill_mjx.method.Method` (the model is :mod:`duskill_mjx.duskill`).

Pretraining: Algorithm 1's loss (L_DHVAE + L_prior). Few-shot (paper, "Downstream Policy
Learning"): the high-level policy pi(z_rho, z_sigma | s_t) = pi_rho(z_rho | s_t)
pi_sigma(z_sigma | z_rho) has the priors' architecture and starts from their parameters;
its loss is L_rec, the guided decoder's noise-prediction error on the target's actions,
with (z_rho, z_sigma) drawn from the policy at the window's first state (reparameterized,
so the gradient reaches the policy). The skill model is an argument that is never updated
and sits behind ``stop_gradient``. Acting: every h steps the policy picks (z_rho, z_sigma)
from s_t; every step the decoder samples a_t.

Online (Table 2): skill-level SAC over :func:`make_duskill_skill_model`, the residual
actor of :mod:`duskill_mjx.agent` on the warmed-up policy's choice [z_rho, z_sigma], in the
standard deviations of the hierarchical prior p_rho(z_rho | s) p_sigma(z_sigma | z_rho)
(p_sigma at p_rho's mean), bounded by the skill agent's tanh.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from duskill_mjx import diffusion
from duskill_mjx.agent import SkillModel, make_skill_agent
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import DuSkill, make_duskill
from duskill_mjx.method import Method


def init_duskill_policy(skill_params):
    """The high-level policy {"pi_rho", "pi_sigma"}: a copy of the priors."""
    return {"pi_rho": skill_params["prior_rho"], "pi_sigma": skill_params["prior_sigma"]}


def merge_policy(skill_params, policy):
    """The skill params a policy acts with: ``skill_params`` behind stop_gradient, its
    priors replaced by the policy's (decode and sample latents with these)."""
    frozen = jax.lax.stop_gradient(skill_params)
    return {**frozen, "prior_rho": policy["pi_rho"], "prior_sigma": policy["pi_sigma"]}


def make_duskill_skill_model(config: DuSkillConfig, model: Optional[DuSkill] = None, *,
                             sample_steps: Optional[int] = None) -> SkillModel:
    """DuSkill's :class:`duskill_mjx.agent.SkillModel`: z = [z_rho, z_sigma] (Z = latent_rho
    + latent_sigma).

    The policy is the few-shot policy (:func:`init_duskill_policy`'s layout, so its warm-up
    applies as is); ``decode`` is the guided diffusion decoder (``sample_steps``: static
    override of the sampler's steps; None: ``config.sample_steps``, the full K-step DDPM);
    ``prior_moments`` are p_rho's at s and p_sigma's at p_rho's mean (the agent's residual
    scale and latent bound).
    """
    model = make_duskill(config) if model is None else model
    lr = config.latent_rho
    rho_mod, sigma_mod = model.modules["prior_rho"], model.modules["prior_sigma"]

    def mode_policy(policy, skill_params, obs):
        z_rho = rho_mod.apply({"params": policy["pi_rho"]}, obs).mean
        z_sigma = sigma_mod.apply({"params": policy["pi_sigma"]}, z_rho).mean
        return jnp.concatenate([z_rho, z_sigma], axis=-1)

    def decode(skill_params, obs, z, k, key):
        return model.decode(skill_params, obs, z[..., :lr], z[..., lr:], key, steps=sample_steps)

    def prior_moments(skill_params, obs):
        # p_rho(. | s), and p_sigma(. | z_rho) at p_rho's mean
        p_rho = rho_mod.apply({"params": skill_params["prior_rho"]}, obs)
        p_sigma = sigma_mod.apply({"params": skill_params["prior_sigma"]}, p_rho.mean)
        return (jnp.concatenate([p_rho.mean, p_sigma.mean], axis=-1),
                jnp.exp(jnp.concatenate([p_rho.log_std, p_sigma.log_std], axis=-1)))

    return SkillModel(config.horizon, config.latent_rho + config.latent_sigma,
                      init_duskill_policy, mode_policy, decode, prior_moments)


def make_duskill_method(config: DuSkillConfig = DuSkillConfig(), *, name: str = "DuSkill",
                        fewshot_lr: Optional[float] = None) -> Method:
    """DuSkill's Method. Its decoder samples as ``config`` says (``sample_steps``: the full
    K-step DDPM by default, a DDIM of fewer steps otherwise), so that a table cell's
    recorded config names its sampler.

    Policy: {"pi_rho", "pi_sigma"} (:func:`init_duskill_policy`). Carry: (z_rho (Lr,),
    z_sigma (Ls,)). Few-shot metrics: ``rec`` (L_rec) and ``pi_rho_std``.
    """
    model = make_duskill(config)
    h = config.horizon

    def pretrain_loss(params, window, key):
        return model.loss(params, window, key)

    def init_policy(params, demos=None, source=None):
        return init_duskill_policy(params)

    def fewshot_loss(policy, params, window, key):
        k_pi, k_rec = jax.random.split(key)
        merged = merge_policy(params, policy)
        obs, actions = window.obs, window.actions  # (B, h, S), (B, h, A)
        z = model.prior(merged, obs[..., 0, :], k_pi)
        steps = obs.shape[:-1]
        z_rho = jnp.broadcast_to(z.z_rho[..., None, :], steps + z.z_rho.shape[-1:])
        z_sigma = jnp.broadcast_to(z.z_sigma[..., None, :], steps + z.z_sigma.shape[-1:])

        def eps_fn(x_k, k):
            return model.eps(merged, x_k, k, obs, z_rho, z_sigma)[0]

        err = diffusion.noise_prediction_loss(eps_fn, model.schedule, actions, k_rec)  # (B, h)
        rec = jnp.mean(jnp.sum(err, axis=-1))
        return rec, {"rec": rec, "pi_rho_std": jnp.mean(jnp.exp(z.p_rho.log_std))}

    def init_carry():
        return (jnp.zeros(config.latent_rho), jnp.zeros(config.latent_sigma))

    def act(params, policy, obs, t, carry, key):
        k_pi, k_dec = jax.random.split(key)
        merged = merge_policy(params, policy)
        z = model.prior(merged, obs[None], k_pi)
        pick = (t % h) == 0
        z_rho = jnp.where(pick, z.z_rho[0], carry[0])
        z_sigma = jnp.where(pick, z.z_sigma[0], carry[1])
        a = model.decode(params, obs[None], z_rho[None], z_sigma[None], k_dec)[0]
        return a, (z_rho, z_sigma)

    def online_agent(sample_steps: Optional[int] = None):
        return make_skill_agent(make_duskill_skill_model(config, model,
                                                         sample_steps=sample_steps))

    return Method(name=name, config=config, horizon=h, init=model.init,
                  pretrain_loss=pretrain_loss, init_policy=init_policy,
                  fewshot_loss=fewshot_loss, init_carry=init_carry, act=act,
                  fewshot_lr=fewshot_lr, online_agent=online_agent)


__all__ = ["init_duskill_policy", "make_duskill_method", "make_duskill_skill_model",
           "merge_policy"]
