"""Table 3's ablations of DuSkill (paper, "Ablation on Skill Diffusion"), on DuSkillConfig:

* DU: SPiRL-c with a plain diffusion decoder. One encoder q(z | s, a) (DuSkill's enc_rho:
  the flattened window of states and actions, latent_rho dims), a prior p(z | s_t)
  (DuSkill's prior_rho) and one noise network eps(x^k, k, s_t, z). No omega, no guidance.
* HDU: DuSkill's hierarchical encoder (enc_rho, enc_sigma with omega) and priors
  (prior_rho, prior_sigma), with one plain noise network eps(x^k, k, s_t, z_rho, z_sigma)
  conditioned on both embeddings in place of the guided pair of heads.

Both reuse DuSkill's modules and code (:func:`duskill_mjx.duskill.make_duskill`'s encode
and prior; its GaussianMLP / EpsMLP sizes, schedule, sampler settings) and differ from it
only in the decoder. Losses (means over the batch, sums over the h steps and action dims):

  DU:  L_rec + beta_rho KL(q || N(0, I)) + KL(sg(q) || p(. | s_t))
  HDU: L_rec + beta_rho KL(q_rho || N(0, I)) + beta_sigma KL(q_sigma || N(0, I))
       + KL(sg(q_rho) || p_rho(. | s_t)) + KL(sg(q_sigma) || p_sigma(. | sg(z_rho)))

with L_rec the noise-prediction error of the decoder (z ~ q reparameterized, k ~ U{1..K}).
Few-shot: as DuSkill, the policy starts from the prior(s) and is trained with L_rec through
the frozen decoder. Acting: every h steps the policy picks the latent(s) from s_t; every
step the decoder samples a_t by reverse diffusion.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp

from duskill_mjx import diffusion
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import make_duskill
from duskill_mjx.method import Method
from duskill_mjx.nets import EpsMLP, gaussian_sample, kl_diag_gaussian

Params = Dict[str, Any]


class PlainDiffusionSkill(NamedTuple):
    """Pure functions of DU (``hierarchical`` False) or HDU (True); see
    :func:`make_plain_diffusion`.

    Attributes:
      config, hierarchical, schedule: as built.
      init(key) -> params: DU {"enc_rho", "prior_rho", "eps"}; HDU additionally
        {"enc_sigma", "prior_sigma"}.
      latents(params, s_t (B..., S), key) -> tuple of latents from the prior(s): DU (z,)
        with z (B..., Lr); HDU (z_rho (B..., Lr), z_sigma (B..., Ls)). Reparameterized.
      eps(params, x_k (B..., A), k (B...) int32, s_t (B..., S), latents) -> (B..., A).
      decode(params, s_t (B..., S), latents, key, *, steps=None) -> a_t (B..., A) in
        [-1, 1] (``steps`` static; None = config.sample_steps).
      rec_loss(params, window, latents with (B, L) arrays, key) -> scalar L_rec.
      loss(params, window, key) -> (scalar, metrics): the pretraining loss.
    """

    config: DuSkillConfig
    hierarchical: bool
    schedule: diffusion.Schedule
    init: Callable[..., Params]
    latents: Callable[..., Tuple[jax.Array, ...]]
    eps: Callable[..., jax.Array]
    decode: Callable[..., jax.Array]
    rec_loss: Callable[..., jax.Array]
    loss: Callable[..., Tuple[jax.Array, Dict[str, jax.Array]]]


def _mean_kl(q, p_mean, p_log_std):
    return jnp.mean(kl_diag_gaussian(q.mean, q.log_std, p_mean, p_log_std))


def make_plain_diffusion(config: DuSkillConfig, hierarchical: bool) -> PlainDiffusionSkill:
    """DU (``hierarchical`` False) or HDU (True) on DuSkill's modules (see the module doc).

    Raises:
      ValueError: config not a DuSkillConfig, or ``hierarchical`` not a bool.
    """
    if not isinstance(config, DuSkillConfig):
        raise ValueError(f"make_plain_diffusion: config must be a DuSkillConfig, got "
                         f"{type(config).__name__}")
    if not isinstance(hierarchical, bool):
        raise ValueError(f"make_plain_diffusion: hierarchical must be a bool, got "
                         f"{hierarchical!r}")
    cfg = config
    base = make_duskill(cfg)
    schedule = base.schedule
    eps_net = EpsMLP(cfg.hidden, cfg.depth, cfg.time_embed_dim)
    keep = (("enc_rho", "enc_sigma", "prior_rho", "prior_sigma") if hierarchical
            else ("enc_rho", "prior_rho"))
    cond = cfg.obs_size + cfg.latent_rho + (cfg.latent_sigma if hierarchical else 0)

    def apply(params, name, x):
        return base.modules[name].apply({"params": params[name]}, x)

    def init(key):
        k_base, k_eps = jax.random.split(key)
        full = base.init(k_base)
        params = {n: full[n] for n in keep}
        params["eps"] = eps_net.init(k_eps, jnp.zeros((1, cfg.action_size)),
                                     jnp.ones((1,), jnp.int32), jnp.zeros((1, cond)))["params"]
        return params

    def latents(params, s_t, key):
        if hierarchical:
            z = base.prior(params, s_t, key)
            return (z.z_rho, z.z_sigma)
        return (gaussian_sample(key, apply(params, "prior_rho", s_t)),)

    def eps(params, x_k, k, s_t, zs):
        return eps_net.apply({"params": params["eps"]}, x_k, k,
                             jnp.concatenate([s_t, *zs], axis=-1))

    def decode(params, s_t, zs, key, *, steps=None):
        steps = cfg.sample_steps if steps is None else steps
        return diffusion.sample(lambda x, k: eps(params, x, k, s_t, zs), schedule, key,
                                s_t.shape[:-1] + (cfg.action_size,), zeta=cfg.zeta,
                                steps=steps, clip_x0=cfg.clip_x0, clip=1.0)

    def rec_loss(params, window, zs, key):
        obs = window.obs  # (B, h, S); the same latents for every step of the window
        zs = tuple(jnp.broadcast_to(z[..., None, :], obs.shape[:-1] + z.shape[-1:]) for z in zs)
        err = diffusion.noise_prediction_loss(lambda x, k: eps(params, x, k, obs, zs),
                                              schedule, window.actions, key)  # (B, h)
        return jnp.mean(jnp.sum(err, axis=-1))

    def loss(params, window, key):
        k_enc, k_rec = jax.random.split(key)
        sg = jax.lax.stop_gradient
        s_0 = window.obs[..., 0, :]
        if hierarchical:
            enc = base.encode(params, window.obs, window.actions, window.omega, k_enc)
            zs = (enc.z_rho, enc.z_sigma)
            kl_rho = _mean_kl(enc.q_rho, 0.0, 0.0)
            kl_sigma = _mean_kl(enc.q_sigma, 0.0, 0.0)
            reg = cfg.beta_rho * kl_rho + cfg.beta_sigma * kl_sigma
            p_rho = apply(params, "prior_rho", s_0)
            p_sigma = apply(params, "prior_sigma", sg(enc.z_rho))
            q_rho, q_sigma = jax.tree.map(sg, (enc.q_rho, enc.q_sigma))
            prior_rho = _mean_kl(q_rho, p_rho.mean, p_rho.log_std)
            prior_sigma = _mean_kl(q_sigma, p_sigma.mean, p_sigma.log_std)
            extra = {"kl_rho": kl_rho, "kl_sigma": kl_sigma, "prior_rho": prior_rho,
                     "prior_sigma": prior_sigma}
            prior_loss = prior_rho + prior_sigma
        else:
            lead = window.obs.shape[:-2]
            x = jnp.concatenate([window.obs.reshape(lead + (-1,)),
                                 window.actions.reshape(lead + (-1,))], axis=-1)
            q = apply(params, "enc_rho", x)
            zs = (gaussian_sample(k_enc, q),)
            kl_rho = _mean_kl(q, 0.0, 0.0)
            reg = cfg.beta_rho * kl_rho
            p = apply(params, "prior_rho", s_0)
            prior_loss = _mean_kl(jax.tree.map(sg, q), p.mean, p.log_std)
            extra = {"kl_rho": kl_rho}
        rec = rec_loss(params, window, zs, k_rec)
        total = rec + reg + prior_loss
        return total, {"loss": total, "rec": rec, "prior": prior_loss, **extra}

    return PlainDiffusionSkill(cfg, hierarchical, schedule, init, latents, eps, decode,
                               rec_loss, loss)


def _make_method(config: DuSkillConfig, hierarchical: bool, name: str,
                 fewshot_lr: Optional[float]) -> Method:
    model = make_plain_diffusion(config, hierarchical)
    h = config.horizon
    priors = ("prior_rho", "prior_sigma") if hierarchical else ("prior_rho",)

    def merged(params, policy):
        """Frozen skill params with the policy in the priors' place."""
        out = dict(jax.lax.stop_gradient(params))
        for p in priors:
            out[p] = policy["pi" + p[len("prior"):]]
        return out

    def init_policy(params, demos=None, source=None):
        return {"pi" + p[len("prior"):]: params[p] for p in priors}

    def fewshot_loss(policy, params, window, key):
        k_pi, k_rec = jax.random.split(key)
        skill = merged(params, policy)
        zs = model.latents(skill, window.obs[..., 0, :], k_pi)
        rec = model.rec_loss(skill, window, zs, k_rec)
        return rec, {"rec": rec}

    def init_carry():
        sizes = (config.latent_rho, config.latent_sigma)[:len(priors)]
        return tuple(jnp.zeros((n,), jnp.float32) for n in sizes)

    def act(params, policy, obs, t, carry, key):
        k_pi, k_dec = jax.random.split(key)
        skill = merged(params, policy)
        new = model.latents(skill, obs, k_pi)
        pick = (t % h) == 0
        zs = tuple(jnp.where(pick, n, c) for n, c in zip(new, carry))
        return model.decode(skill, obs, zs, k_dec), zs

    return Method(name=name, config=config, horizon=h, init=model.init,
                  pretrain_loss=model.loss, init_policy=init_policy,
                  fewshot_loss=fewshot_loss, init_carry=init_carry, act=act,
                  fewshot_lr=fewshot_lr)


def make_du_method(config: DuSkillConfig = DuSkillConfig(), *, name: str = "DU",
                   fewshot_lr: Optional[float] = None) -> Method:
    """DU as a Method. Policy {"pi_rho"}; carry (z (Lr,),). Its decoder samples as
    ``config.sample_steps`` says, as DuSkill's does."""
    return _make_method(config, False, name, fewshot_lr)


def make_hdu_method(config: DuSkillConfig = DuSkillConfig(), *, name: str = "HDU",
                    fewshot_lr: Optional[float] = None) -> Method:
    """HDU as a Method. Policy {"pi_rho", "pi_sigma"}; carry (z_rho (Lr,), z_sigma (Ls,))."""
    return _make_method(config, True, name, fewshot_lr)


__all__ = ["PlainDiffusionSkill", "make_du_method", "make_hdu_method", "make_plain_diffusion"]
