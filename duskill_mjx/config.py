"""Hyperparameters of DuSkill's offline skill diffusion (paper Table "DuSkill", appendix).

Every default names its source: "paper" is the DuSkill hyperparameter table of the
appendix (Implementation Details), "paper text" the Approach section, and "ours" a choice
the paper leaves open.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

from envs.tasks import OMEGA_MAX


def is_number(v) -> bool:
    """A finite Python int or float, not a bool (the config checks' "number")."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def is_int(v) -> bool:
    """A Python int, not a bool."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_positive_int(v) -> bool:
    """A Python int >= 1, not a bool."""
    return is_int(v) and v >= 1


@dataclasses.dataclass(frozen=True)
class DuSkillConfig:
    """Configuration of the DuSkill model, its losses, sampler and optimiser.

    Raises (from ``__post_init__``):
      ValueError: naming the field, for a non-positive size / step count / rate, a
        negative loss weight or temperature, delta outside [0, 1], a beta schedule not
        satisfying 0 < beta_start <= beta_end < 1, sample_steps outside [1, K], or
        log_std_min >= log_std_max.
    """

    # --- optimisation --------------------------------------------------------------
    lr: float = 1e-3  # paper: learning rate 1e-3 (Adam: ours, the paper names no optimiser)
    batch_size: int = 128  # paper: batch size 128
    num_steps: int = 100_000  # paper: timestep 1e5 (gradient steps)

    # --- networks ------------------------------------------------------------------
    hidden: int = 128  # paper: "5 layers of 128 size MLP" (encoders, priors, decoders)
    depth: int = 5  # paper: 5 layers; ours: read as 5 hidden Dense layers + a linear output
    time_embed_dim: int = 32  # ours: sinusoidal embedding size of the diffusion step k
    log_std_min: float = -10.0  # ours: clip of the Gaussian heads' log-std
    log_std_max: float = 2.0  # ours

    # --- skills ----------------------------------------------------------------------
    horizon: int = 10  # paper: skill length h = 10
    latent_rho: int = 32  # paper: latent size 32 (domain-invariant z_rho)
    latent_sigma: int = 32  # paper: latent size 32 (domain-variant z_sigma; ours: same size)
    obs_size: int = 80  # ours: envs.OBS_SIZE of this reproduction's Meta-World scene
    action_size: int = 4  # ours: envs.ACTION_SIZE (Meta-World xyz + gripper)
    omega_max: float = OMEGA_MAX  # ours: omega in [0, 8] enters the encoder as omega / 8

    # --- losses ----------------------------------------------------------------------
    beta_rho: float = 5e-4  # paper: beta_rho
    beta_sigma: float = 1e-4  # paper: beta_sigma
    head_loss_weight: float = 0.0  # ours: weight of each eps head's own noise loss added
    #   to the paper's combined-decoder loss (0 = exactly the paper's L_rec)

    # --- diffusion -------------------------------------------------------------------
    diffusion_steps: int = 50  # paper: denoising timesteps K = 50
    delta: float = 0.5  # paper: guidance weight delta
    # paper: "linear scheduler" without endpoints. DDPM's 1e-4..0.02 are for K = 1000; at
    # K = 50 they leave alpha_bar_K = 0.60, so x^K would not be ~N(0, I) as the paper's
    # sampler assumes. Ours: the step-count-scaled linear schedule of improved DDPM
    # (Nichol & Dhariwal 2021): (1000 / K) * (1e-4, 0.02) = (2e-3, 0.4), alpha_bar_K = 8e-6.
    beta_start: float = 2e-3  # ours (see above): beta_1
    beta_end: float = 0.4  # ours (see above): beta_K
    zeta: float = 0.0  # paper text: low-temperature sampling, zeta^k = 0
    sample_steps: Optional[int] = None  # ours: None = full K-step DDPM; < K = DDIM (eta 0)
    clip_x0: bool = True  # ours: clip the sampler's x0-prediction to [-1, 1] (as in
    #   Diffusion-QL / Decision Diffuser code); the final action is always clipped
    fuse_heads: Optional[bool] = None  # ours, speed only: run eps_rho and eps_sigma as one
    #   batched MLP (needs latent_rho == latent_sigma); the same function up to float
    #   rounding, half the kernel launches per denoising step. None: fused when the latent
    #   sizes are equal (:attr:`fused_heads`). On one H100 (benchmarks/pretrain.py
    #   --fuse-heads 0 1) it took 1e5 pretraining steps from 61.2 s to 58.8 s for 1 seed and
    #   from 84.5 s to 76.8 s for 8; the Table-1 cells published before it ran unfused.

    def __post_init__(self):
        def fail(name, why):
            raise ValueError(f"DuSkillConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("batch_size", "num_steps", "hidden", "depth", "time_embed_dim", "horizon",
                     "latent_rho", "latent_sigma", "obs_size", "action_size", "diffusion_steps"):
            v = getattr(self, name)
            if not is_positive_int(v):
                fail(name, "must be an int >= 1")
        for name in ("lr", "omega_max", "beta_start", "beta_end"):
            v = getattr(self, name)
            if not is_number(v) or v <= 0:
                fail(name, "must be a finite number > 0")
        for name in ("beta_rho", "beta_sigma", "head_loss_weight", "zeta"):
            v = getattr(self, name)
            if not is_number(v) or v < 0:
                fail(name, "must be a finite number >= 0")
        if not is_number(self.delta) or not 0.0 <= self.delta <= 1.0:
            fail("delta", "must be in [0, 1]")
        if self.beta_end < self.beta_start:
            fail("beta_end", f"must be >= beta_start={self.beta_start!r}")
        if self.beta_end >= 1.0:
            fail("beta_end", "must be < 1")
        if self.sample_steps is not None:
            v = self.sample_steps
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= self.diffusion_steps:
                fail("sample_steps", f"must be None or an int in [1, diffusion_steps="
                                     f"{self.diffusion_steps}]")
        for name in ("log_std_min", "log_std_max"):
            if not is_number(getattr(self, name)):
                fail(name, "must be a finite number")
        if not self.log_std_min < self.log_std_max:
            fail("log_std_min", f"must be < log_std_max={self.log_std_max!r}")
        if self.time_embed_dim % 2:
            fail("time_embed_dim", "must be even")
        if self.fuse_heads is not None and not isinstance(self.fuse_heads, bool):
            fail("fuse_heads", "must be None or a bool")
        if self.fuse_heads and self.latent_rho != self.latent_sigma:
            fail("fuse_heads", f"needs latent_rho == latent_sigma (here {self.latent_rho} and "
                               f"{self.latent_sigma})")

    @property
    def fused_heads(self) -> bool:
        """Whether the eps heads run as one batched MLP (``fuse_heads``, resolved)."""
        if self.fuse_heads is None:
            return self.latent_rho == self.latent_sigma
        return self.fuse_heads


SAMPLER_FIELDS = ("zeta", "sample_steps", "clip_x0")
"""DuSkillConfig fields that only the reverse-diffusion sampler reads (evaluation and
online rollouts): pretraining and the few-shot step compute the same with any values of
them, so models pretrained under one sampler serve every other."""


def pretraining_view(config):
    """``config`` with its :data:`SAMPLER_FIELDS` (where it has them) at their defaults: what
    a pretraining identity records, so that e.g. a DDIM evaluation reuses the models of the
    full sampler's. A config without those fields is returned as it is."""
    names = {f.name: f for f in dataclasses.fields(config)}
    reset = {n: names[n].default for n in SAMPLER_FIELDS
             if n in names and names[n].default is not dataclasses.MISSING}
    return dataclasses.replace(config, **reset) if reset else config


__all__ = ["DuSkillConfig", "SAMPLER_FIELDS", "pretraining_view"]
