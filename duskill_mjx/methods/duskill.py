"""DuSkill as a :class:`duskill_mjx.method.Method` (the model is :mod:`duskill_mjx.duskill`).

Pretraining: Algorithm 1's loss (L_DHVAE + L_prior). Few-shot: the high-level policy
pi_rho(z_rho | s) pi_sigma(z_sigma | z_rho), started from the priors, fine-tuned with
L_rec through the frozen guided decoder (:mod:`duskill_mjx.fewshot`). Acting: every h
steps the policy picks (z_rho, z_sigma) from s_t; every step the decoder samples a_t.

DuSkill* (``finetune_decoder=True``; ours, a diagnostic, not a paper column): the same
pretraining (it loads DuSkill's models), but its few-shot also fine-tunes a copy of the
decoder's noise networks eps_rho / eps_sigma, as SPiRL-c* does its decoder, and it acts
with that decoder.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from duskill_mjx.config import DuSkillConfig
from duskill_mjx.duskill import make_duskill
from duskill_mjx.fewshot import make_fewshot
from duskill_mjx.method import Method


def make_duskill_method(config: DuSkillConfig = DuSkillConfig(), *,
                        name: Optional[str] = None, fewshot_lr=None,
                        finetune_decoder: bool = False) -> Method:
    """DuSkill's Method. Its decoder samples as ``config`` says (``sample_steps``: the full
    K-step DDPM by default, a DDIM of fewer steps otherwise), so that a table cell's
    recorded config names its sampler. ``finetune_decoder`` makes DuSkill*: the policy
    also holds {"eps_rho", "eps_sigma"}, fine-tuned with it; it pretrains as DuSkill
    (``pretrain_name`` "duskill"). ``name``: the table name (None: "DuSkill" or
    "DuSkill*").

    Raises:
      ValueError: ``finetune_decoder`` not a bool.
    """
    if not isinstance(finetune_decoder, bool):
        raise ValueError(f"make_duskill_method: finetune_decoder must be a bool, got "
                         f"{finetune_decoder!r}")
    if name is None:
        name = "DuSkill*" if finetune_decoder else "DuSkill"
    model = make_duskill(config)
    fs = make_fewshot(config, model, lr=fewshot_lr, finetune_decoder=finetune_decoder)
    h = config.horizon

    def pretrain_loss(params, window, key):
        return model.loss(params, window, key)

    def init_policy(params, demos=None, source=None):
        return fs.init_policy(params)

    def init_carry():
        return (jnp.zeros(config.latent_rho), jnp.zeros(config.latent_sigma))

    def act(params, policy, obs, t, carry, key):
        k_pi, k_dec = jax.random.split(key)
        new_rho, new_sigma = fs.act_latents(policy, params, obs[None], k_pi)
        pick = (t % h) == 0
        z_rho = jnp.where(pick, new_rho[0], carry[0])
        z_sigma = jnp.where(pick, new_sigma[0], carry[1])
        # DuSkill decodes with the pretrained params; DuSkill* with its fine-tuned decoder.
        decoder = fs.merge(policy, params) if finetune_decoder else params
        a = model.decode(decoder, obs[None], z_rho[None], z_sigma[None], k_dec)[0]
        return a, (z_rho, z_sigma)

    return Method(name=name, config=config, horizon=h, init=model.init,
                  pretrain_loss=pretrain_loss, init_policy=init_policy,
                  fewshot_loss=fs.loss, init_carry=init_carry, act=act,
                  fewshot_lr=fewshot_lr,
                  # DuSkill* pretrains exactly as DuSkill (registry name)
                  pretrain_name="duskill" if finetune_decoder else None)
