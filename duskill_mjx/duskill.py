"""DuSkill's offline skill diffusion model (paper Section "Offline Skill Diffusion").

Modules (each a Flax Linen module with its own entry in the params dict):

* ``enc_rho``    q_rho(z_rho | s, a): domain-invariant encoder, an MLP over the
  flattened window [s_t..s_{t+h-1}, a_t..a_{t+h-1}] (the appendix's "5 layers of 128 size
  MLP"; no LSTM).
* ``enc_sigma``  q_sigma(z_sigma | z_rho, omega): domain-variant encoder over
  [z_rho, omega_t/8..omega_{t+h-1}/8]; omega in [0, 8] is scaled to [0, 1] and all h values
  are given, so a window crossing a stage boundary sees both omegas.
* ``prior_rho``  p_rho(z_rho | s_t) and ``prior_sigma`` p_sigma(z_sigma | z_rho).
* ``eps_rho``    eps_rho(x^k, k, s_t, z_rho) and ``eps_sigma`` eps_sigma(x^k, k, s_t, z_sigma),
  combined by guidance as eps = (1 - delta) eps_rho + delta eps_sigma (the paper's text;
  its Eq. swaps the z subscripts).

Losses per window batch (means over the batch; sums over the h steps, the action dims
and the latent dims):

* L_rec    = sum_t ||eps(x^k, k, s_t, z_rho, z_sigma) - eta||^2 (the paper's L_rec of the
  combined decoder, with z ~ q reparameterised, k ~ U{1..K} and eta drawn per step t).
  Both heads learn only through the combination, as in the paper's Eq.; with
  ``head_loss_weight`` w > 0 (ours) w times each head's own noise loss is added.
* L_DHVAE  = L_rec + beta_rho KL(q_rho || N(0, I)) + beta_sigma KL(q_sigma || N(0, I)).
  The paper writes the KL arguments as (p || q); we use the ELBO's KL(q || p). Its aspect
  regulariser's prior p(z_sigma | z_rho) is "set to be unit Gaussian".
* L_prior  = KL(sg(q_rho) || p_rho(. | s_t)) + KL(sg(q_sigma) || p_sigma(. | sg(z_rho))),
  sg = jax.lax.stop_gradient (the encoders are not moved by L_prior).

Algorithm 1 updates the encoders with L_DHVAE, the priors with L_prior and the decoders
with L_rec in each iteration. One Adam step on L_DHVAE + L_prior is that update: the
stop-gradients keep L_prior off the encoders, the KL terms do not touch the decoders and
Adam is per-parameter, so each module group gets exactly its loss's gradient.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from duskill_mjx import diffusion
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.method import make_adam_update
from duskill_mjx.nets import (EpsMLP, Gaussian, GaussianMLP, gaussian_sample,
                              kl_diag_gaussian)

Params = Dict[str, Any]
MODULE_NAMES = ("enc_rho", "enc_sigma", "prior_rho", "prior_sigma", "eps_rho", "eps_sigma")


class Encoded(NamedTuple):
    """Posterior of a batch of windows.

    Attributes:
      z_rho: (..., latent_rho) sample of q_rho.
      z_sigma: (..., latent_sigma) sample of q_sigma(. | z_rho, omega).
      q_rho: Gaussian of (..., latent_rho) arrays.
      q_sigma: Gaussian of (..., latent_sigma) arrays.
    """

    z_rho: jax.Array
    z_sigma: jax.Array
    q_rho: Gaussian
    q_sigma: Gaussian


class PriorSample(NamedTuple):
    """Prior sample for states s_t.

    Attributes:
      z_rho: (..., latent_rho) sample of p_rho(. | s_t).
      z_sigma: (..., latent_sigma) sample of p_sigma(. | z_rho).
      p_rho: Gaussian of (..., latent_rho) arrays.
      p_sigma: Gaussian of (..., latent_sigma) arrays.
    """

    z_rho: jax.Array
    z_sigma: jax.Array
    p_rho: Gaussian
    p_sigma: Gaussian


class DuSkill(NamedTuple):
    """Pure functions of a DuSkill model (see ``make_duskill``)."""

    config: DuSkillConfig
    modules: Dict[str, nn.Module]
    schedule: diffusion.Schedule
    init: Callable[..., Params]
    loss: Callable[..., Tuple[jax.Array, Dict[str, jax.Array]]]
    encode: Callable[..., Encoded]
    prior: Callable[..., PriorSample]
    eps: Callable[..., Tuple[jax.Array, jax.Array, jax.Array]]
    decode: Callable[..., jax.Array]


def _mean_kl(q: Gaussian, p_mean, p_log_std) -> jax.Array:
    return jnp.mean(kl_diag_gaussian(q.mean, q.log_std, p_mean, p_log_std))


def make_duskill(config: DuSkillConfig) -> DuSkill:
    """Builds the DuSkill model of ``config``; all returned functions are pure and jittable.

    Returned functions (B... = any leading batch dims, h = config.horizon, S = obs_size,
    A = action_size, Lr / Ls = latent_rho / latent_sigma):

      init(key) -> params: dict of the six modules' Flax params (``MODULE_NAMES``).
      encode(params, obs_window (B..., h, S), act_window (B..., h, A), omega (B..., h) in
        [0, omega_max], key) -> Encoded.
      prior(params, s_t (B..., S), key) -> PriorSample.
      eps(params, x_k (B..., A), k (B...) int32 in [1, K], s_t (B..., S), z_rho (B..., Lr),
        z_sigma (B..., Ls), delta=config.delta, stacked=None) -> (combined, eps_rho,
        eps_sigma), each (B..., A); with ``config.fused_heads`` both heads run as one
        batched MLP (``stacked``: their stacked parameters, if already at hand).
      decode(params, s_t (B..., S), z_rho (B..., Lr), z_sigma (B..., Ls), key, *, delta=None,
        zeta=None, steps=None) -> a_t (B..., A) in [-1, 1] by reverse diffusion (defaults:
        config.delta, config.zeta, config.sample_steps; ``steps`` is static).
      loss(params, window, key) -> (L_DHVAE + L_prior scalar, metrics dict of scalars);
        ``window`` has obs (B, h, S), actions (B, h, A), omega (B, h) (a data.Window).
    """
    cfg = config
    schedule = diffusion.Schedule.linear(cfg.diffusion_steps, cfg.beta_start, cfg.beta_end)
    gauss = lambda latent: GaussianMLP(cfg.hidden, cfg.depth, latent, cfg.log_std_min,
                                       cfg.log_std_max)
    modules = {
        "enc_rho": gauss(cfg.latent_rho),
        "enc_sigma": gauss(cfg.latent_sigma),
        "prior_rho": gauss(cfg.latent_rho),
        "prior_sigma": gauss(cfg.latent_sigma),
        "eps_rho": EpsMLP(cfg.hidden, cfg.depth, cfg.time_embed_dim),
        "eps_sigma": EpsMLP(cfg.hidden, cfg.depth, cfg.time_embed_dim),
    }

    def apply(params, name, *args):
        return modules[name].apply({"params": params[name]}, *args)

    def init(key: jax.Array) -> Params:
        h, s, a = cfg.horizon, cfg.obs_size, cfg.action_size
        dummies = {
            "enc_rho": (jnp.zeros((1, h * (s + a))),),
            "enc_sigma": (jnp.zeros((1, cfg.latent_rho + h)),),
            "prior_rho": (jnp.zeros((1, s)),),
            "prior_sigma": (jnp.zeros((1, cfg.latent_rho)),),
            "eps_rho": (jnp.zeros((1, a)), jnp.ones((1,), jnp.int32),
                        jnp.zeros((1, s + cfg.latent_rho))),
            "eps_sigma": (jnp.zeros((1, a)), jnp.ones((1,), jnp.int32),
                          jnp.zeros((1, s + cfg.latent_sigma))),
        }
        keys = dict(zip(MODULE_NAMES, jax.random.split(key, len(MODULE_NAMES))))
        return {n: modules[n].init(keys[n], *dummies[n])["params"] for n in MODULE_NAMES}

    def encode(params: Params, obs_window: jax.Array, act_window: jax.Array,
               omega: jax.Array, key: jax.Array) -> Encoded:
        lead = obs_window.shape[:-2]
        x = jnp.concatenate([obs_window.reshape(lead + (-1,)),
                             act_window.reshape(lead + (-1,))], axis=-1)
        k_rho, k_sigma = jax.random.split(key)
        q_rho = apply(params, "enc_rho", x)
        z_rho = gaussian_sample(k_rho, q_rho)
        q_sigma = apply(params, "enc_sigma",
                        jnp.concatenate([z_rho, omega / cfg.omega_max], axis=-1))
        return Encoded(z_rho, gaussian_sample(k_sigma, q_sigma), q_rho, q_sigma)

    def prior(params: Params, s_t: jax.Array, key: jax.Array) -> PriorSample:
        k_rho, k_sigma = jax.random.split(key)
        p_rho = apply(params, "prior_rho", s_t)
        z_rho = gaussian_sample(k_rho, p_rho)
        p_sigma = apply(params, "prior_sigma", z_rho)
        return PriorSample(z_rho, gaussian_sample(k_sigma, p_sigma), p_rho, p_sigma)

    def stack_heads(params: Params):
        """The two eps heads' parameters stacked on a leading axis of 2 (fuse_heads)."""
        return jax.tree.map(lambda a, b: jnp.stack([a, b]), params["eps_rho"],
                            params["eps_sigma"])

    def eps(params: Params, x_k, k, s_t, z_rho, z_sigma, delta=None, stacked=None):
        delta = cfg.delta if delta is None else delta
        c_rho = jnp.concatenate([s_t, z_rho], axis=-1)
        c_sigma = jnp.concatenate([s_t, z_sigma], axis=-1)
        if cfg.fused_heads:  # one vmapped MLP over the stacked heads (same module type)
            stacked = stack_heads(params) if stacked is None else stacked
            both = jax.vmap(lambda p, c: modules["eps_rho"].apply({"params": p}, x_k, k, c))(
                stacked, jnp.stack([c_rho, c_sigma]))
            e_rho, e_sigma = both[0], both[1]
        else:
            e_rho = apply(params, "eps_rho", x_k, k, c_rho)
            e_sigma = apply(params, "eps_sigma", x_k, k, c_sigma)
        return (1.0 - delta) * e_rho + delta * e_sigma, e_rho, e_sigma

    def decode(params: Params, s_t, z_rho, z_sigma, key, *, delta=None, zeta=None,
               steps=None) -> jax.Array:
        zeta = cfg.zeta if zeta is None else zeta
        steps = cfg.sample_steps if steps is None else steps
        # Stacked once here, not in every one of the sampler's K steps.
        stacked = stack_heads(params) if cfg.fused_heads else None
        eps_fn = lambda x, k: eps(params, x, k, s_t, z_rho, z_sigma, delta, stacked)[0]
        return diffusion.sample(eps_fn, schedule, key, s_t.shape[:-1] + (cfg.action_size,),
                                zeta=zeta, steps=steps, clip_x0=cfg.clip_x0, clip=1.0)

    def loss(params: Params, window, key: jax.Array):
        k_enc, k_rec = jax.random.split(key)
        obs, actions = window.obs, window.actions  # (B, h, S), (B, h, A)
        enc = encode(params, obs, actions, window.omega, k_enc)
        steps_shape = obs.shape[:-1]  # (B, h): the same z for every step of the window
        z_rho = jnp.broadcast_to(enc.z_rho[..., None, :], steps_shape + enc.z_rho.shape[-1:])
        z_sigma = jnp.broadcast_to(enc.z_sigma[..., None, :],
                                   steps_shape + enc.z_sigma.shape[-1:])

        def eps_fn(x_k, k):
            combined, e_rho, e_sigma = eps(params, x_k, k, obs, z_rho, z_sigma)
            return {"combined": combined, "rho": e_rho, "sigma": e_sigma}

        err = diffusion.noise_prediction_loss(eps_fn, schedule, actions, k_rec)  # each (B, h)
        per_window = {n: jnp.mean(jnp.sum(e, axis=-1)) for n, e in err.items()}
        rec = per_window["combined"]
        kl_rho = _mean_kl(enc.q_rho, 0.0, 0.0)
        kl_sigma = _mean_kl(enc.q_sigma, 0.0, 0.0)
        dhvae = (rec + cfg.beta_rho * kl_rho + cfg.beta_sigma * kl_sigma
                 + cfg.head_loss_weight * (per_window["rho"] + per_window["sigma"]))

        sg = jax.lax.stop_gradient
        q_rho, q_sigma = jax.tree.map(sg, (enc.q_rho, enc.q_sigma))
        p_rho = apply(params, "prior_rho", obs[..., 0, :])
        p_sigma = apply(params, "prior_sigma", sg(enc.z_rho))
        prior_rho = _mean_kl(q_rho, p_rho.mean, p_rho.log_std)
        prior_sigma = _mean_kl(q_sigma, p_sigma.mean, p_sigma.log_std)
        prior_loss = prior_rho + prior_sigma

        total = dhvae + prior_loss
        metrics = {
            "loss": total, "dhvae": dhvae, "rec": rec,
            "rec_rho_head": per_window["rho"], "rec_sigma_head": per_window["sigma"],
            "kl_rho": kl_rho, "kl_sigma": kl_sigma,
            "prior": prior_loss, "prior_rho": prior_rho, "prior_sigma": prior_sigma,
            "q_rho_std": jnp.mean(jnp.exp(enc.q_rho.log_std)),
            "q_sigma_std": jnp.mean(jnp.exp(enc.q_sigma.log_std)),
        }
        return total, metrics

    return DuSkill(cfg, modules, schedule, init, loss, encode, prior, eps, decode)


def make_update(config: DuSkillConfig, model: Optional[DuSkill] = None):
    """Algorithm 1's training step as one Adam(config.lr) step on L_DHVAE + L_prior.

    Returns:
      (init_opt_state, update):
        init_opt_state(params) -> opt_state.
        update(params, opt_state, window, key) -> (params, opt_state, metrics): pure and
          jittable / vmappable; metrics are ``loss``'s plus ``grad_norm``.
    """
    model = make_duskill(config) if model is None else model
    return make_adam_update(model.loss, config.lr, grad_norm=True)


__all__ = ["DuSkill", "Encoded", "MODULE_NAMES", "PriorSample", "kl_diag_gaussian",
           "make_duskill", "make_update"]
