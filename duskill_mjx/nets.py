"""Small Flax Linen building blocks: MLPs, diagonal-Gaussian heads, step embeddings.

Shapes use ``...`` for any leading batch dimensions; every module acts on the last axis.
Activations: ReLU in the encoders and priors (as SPiRL's MLPs), SiLU in the noise
networks, whose output must be smooth in x^k because the sampler integrates it.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp


class Gaussian(NamedTuple):
    """A diagonal Gaussian: mean (..., d) and log-std (..., d)."""

    mean: jax.Array
    log_std: jax.Array


def gaussian_sample(key: jax.Array, dist: Gaussian) -> jax.Array:
    """Reparameterised sample mean + exp(log_std) * eps, shape (..., d)."""
    return dist.mean + jnp.exp(dist.log_std) * jax.random.normal(key, dist.mean.shape,
                                                                 dist.mean.dtype)


def gaussian_log_prob(dist: Gaussian, x: jax.Array) -> jax.Array:
    """log N(x; mean, diag(exp(2 log_std))) summed over the last axis: (..., d) -> (...)."""
    z = (x - dist.mean) * jnp.exp(-dist.log_std)
    return jnp.sum(-0.5 * z ** 2 - dist.log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def kl_diag_gaussian(mu1: jax.Array, logstd1: jax.Array, mu2: jax.Array,
                     logstd2: jax.Array) -> jax.Array:
    """Closed-form KL(N(mu1, s1^2) || N(mu2, s2^2)) of diagonal Gaussians.

    Args:
      mu1, logstd1: (..., d) the first distribution (q).
      mu2, logstd2: (..., d) the second (p); broadcastable, e.g. 0.0 for N(0, I).

    Returns:
      (...) the KL summed over the last axis:
      sum(logstd2 - logstd1 + (s1^2 + (mu1 - mu2)^2) / (2 s2^2) - 1/2).
    """
    var_ratio = jnp.exp(2.0 * (logstd1 - logstd2))
    mahal = (mu1 - mu2) ** 2 * jnp.exp(-2.0 * logstd2)
    return jnp.sum(logstd2 - logstd1 + 0.5 * (var_ratio + mahal) - 0.5, axis=-1)


def timestep_embedding(k: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding of diffusion steps (Transformer / DDPM style).

    Args:
      k: (...) int or float step indices.
      dim: even embedding size.

    Returns:
      (..., dim) float32 [sin(k f_0..f_{d/2-1}), cos(k f_0..f_{d/2-1})] with
      f_i = max_period^(-i / (d/2)).
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(k, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class MLP(nn.Module):
    """``depth`` hidden Dense(features) layers with ``activation`` (each with a LayerNorm
    before the activation if ``layer_norm``), then an optional linear Dense(out_features).
    (..., d_in) -> (..., out_features or features)."""

    features: int
    depth: int
    out_features: Optional[int] = None
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(self.depth):
            x = nn.Dense(self.features)(x)
            x = self.activation(nn.LayerNorm()(x) if self.layer_norm else x)
        if self.out_features is not None:
            x = nn.Dense(self.out_features)(x)
        return x


class GaussianMLP(nn.Module):
    """MLP to a diagonal Gaussian over ``latent`` dims, log-std clipped to
    [log_std_min, log_std_max]. (..., d_in) -> Gaussian((..., latent), (..., latent))."""

    features: int
    depth: int
    latent: int
    log_std_min: float = -10.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, x: jax.Array) -> Gaussian:
        out = MLP(self.features, self.depth, 2 * self.latent, nn.relu)(x)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return Gaussian(mean, jnp.clip(log_std, self.log_std_min, self.log_std_max))


class EpsMLP(nn.Module):
    """Noise predictor eps(x^k, k, cond): SiLU MLP over [x^k, emb(k), cond].

    Call args:
      x: (..., d) the noisy sample x^k.
      k: (...) int diffusion step in [1, K].
      cond: (..., c) conditioning, or None.

    Returns:
      (..., d) predicted noise.
    """

    features: int
    depth: int
    time_embed_dim: int = 32

    @nn.compact
    def __call__(self, x: jax.Array, k: jax.Array, cond: Optional[jax.Array] = None
                 ) -> jax.Array:
        parts = [x, timestep_embedding(k, self.time_embed_dim)]
        if cond is not None:
            parts.append(cond)
        h = jnp.concatenate(parts, axis=-1)
        return MLP(self.features, self.depth, x.shape[-1], nn.silu)(h)


__all__ = ["EpsMLP", "Gaussian", "GaussianMLP", "MLP", "gaussian_log_prob", "gaussian_sample",
           "kl_diag_gaussian", "timestep_embedding"]
