"""DDPM utilities (Ho et al. 2020), independent of DuSkill.

Conventions: steps k run over 1..K; the schedule's arrays have length K and entry
[k - 1] belongs to step k; alpha_bar_0 = 1. ``eps_fn(x_k, k)`` takes x_k (..., d) and int32
k (...) and returns the predicted noise (..., d) (or, for ``noise_prediction_loss``, any
pytree of such predictions).
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Schedule:
    """A variance schedule of K steps; every field is a (K,) float32 array.

    Attributes:
      betas: beta_k.
      alphas: alpha_k = 1 - beta_k.
      alpha_bars: prod_{j<=k} alpha_j.
      alpha_bars_prev: alpha_bar_{k-1} (1 at k = 1).
      posterior_std: sqrt(beta~_k), beta~_k = beta_k (1 - alpha_bar_{k-1}) / (1 - alpha_bar_k),
        the std of q(x_{k-1} | x_k, x_0); 0 at k = 1.
    """

    betas: jax.Array
    alphas: jax.Array
    alpha_bars: jax.Array
    alpha_bars_prev: jax.Array
    posterior_std: jax.Array

    @property
    def num_steps(self) -> int:
        """K (static: the arrays' length)."""
        return self.betas.shape[0]

    @classmethod
    def from_betas(cls, betas) -> "Schedule":
        """Schedule of the given (K,) betas, each in (0, 1)."""
        betas = np.asarray(betas, np.float64)
        if betas.ndim != 1 or betas.size == 0 or not np.all((betas > 0) & (betas < 1)):
            raise ValueError(f"Schedule.from_betas: betas must be a non-empty 1-D array in (0, 1), "
                             f"got shape {betas.shape}")
        alphas = 1.0 - betas
        alpha_bars = np.cumprod(alphas)
        prev = np.concatenate([[1.0], alpha_bars[:-1]])
        post_var = betas * (1.0 - prev) / (1.0 - alpha_bars)
        f = lambda a: jnp.asarray(a, jnp.float32)
        return cls(f(betas), f(alphas), f(alpha_bars), f(prev), f(np.sqrt(post_var)))

    @classmethod
    def linear(cls, num_steps: int, beta_start: float, beta_end: float) -> "Schedule":
        """Linear betas from beta_start (k = 1) to beta_end (k = K)."""
        if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) \
                or num_steps < 1:
            raise ValueError(f"Schedule.linear: num_steps must be an int >= 1, got {num_steps!r}")
        return cls.from_betas(np.linspace(beta_start, beta_end, int(num_steps)))


def _at(arr: jax.Array, k: jax.Array, ndim: int) -> jax.Array:
    """arr[k - 1] shaped (k.shape + (1,) * (ndim - k.ndim)) to broadcast against x."""
    v = arr[jnp.asarray(k) - 1]
    return v.reshape(v.shape + (1,) * (ndim - v.ndim))


def q_sample(schedule: Schedule, x0: jax.Array, k: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward diffusion x^k = sqrt(alpha_bar_k) x0 + sqrt(1 - alpha_bar_k) noise.

    Args:
      x0: (..., d) clean samples.
      k: (...) int steps in [1, K] (or a scalar).
      noise: (..., d) standard normal noise.

    Returns:
      (..., d) x^k.
    """
    ab = _at(schedule.alpha_bars, k, x0.ndim)
    return jnp.sqrt(ab) * x0 + jnp.sqrt(1.0 - ab) * noise


def noise_prediction_loss(eps_fn: Callable[[jax.Array, jax.Array], Any], schedule: Schedule,
                          x0: jax.Array, key: jax.Array) -> Any:
    """DDPM's simple loss ||eps_fn(x^k, k) - noise||^2 with k ~ U{1..K}, noise ~ N(0, I).

    Args:
      eps_fn: (x^k (..., d), k (...)) -> a (..., d) prediction or a pytree of them.
      x0: (..., d) clean samples; each gets its own k and noise.

    Returns:
      The squared error summed over the last axis, (...), with eps_fn's output structure
      (not averaged: the caller reduces).
    """
    k_key, n_key = jax.random.split(key)
    k = jax.random.randint(k_key, x0.shape[:-1], 1, schedule.num_steps + 1, dtype=jnp.int32)
    noise = jax.random.normal(n_key, x0.shape, x0.dtype)
    pred = eps_fn(q_sample(schedule, x0, k, noise), k)
    return jax.tree.map(lambda e: jnp.sum((e - noise) ** 2, axis=-1), pred)


def ddim_timesteps(num_steps: int, steps: int) -> np.ndarray:
    """(steps,) int32 strided steps K = tau_1 > ... > tau_S >= 1, evenly spaced over [1, K]."""
    if not 1 <= steps <= num_steps:
        raise ValueError(f"ddim_timesteps: steps must be in [1, {num_steps}], got {steps!r}")
    return np.round(np.linspace(num_steps, 1, steps)).astype(np.int32)


def sample(eps_fn: Callable[[jax.Array, jax.Array], jax.Array], schedule: Schedule,
           key: jax.Array, shape: Sequence[int], zeta: float = 0.0,
           steps: Optional[int] = None, clip_x0: bool = False,
           clip: Optional[float] = 1.0) -> jax.Array:
    """Reverse diffusion from x^K ~ N(0, I) to x^0, as a lax.scan.

    With ``steps`` None (or K), DDPM ancestral sampling over all K steps:
      x^{k-1} = 1/sqrt(alpha_k) (x^k - beta_k / sqrt(1 - alpha_bar_k) eps) + zeta sigma_k z,
    sigma_k the posterior std (0 at k = 1); zeta = 0 is the paper's low temperature. With
    ``clip_x0`` the mean is instead the posterior mean of the x0-prediction
    (x^k - sqrt(1 - alpha_bar_k) eps) / sqrt(alpha_bar_k) clipped to [-clip, clip] (the
    same value whenever the prediction lies inside).

    With ``steps`` < K, deterministic DDIM (eta = 0) over ``ddim_timesteps(K, steps)``:
      x^{prev} = sqrt(alpha_bar_prev) x0_hat + sqrt(1 - alpha_bar_prev) eps;
    zeta is ignored.

    Args:
      eps_fn: (x^k (*shape), k (*shape[:-1]) int32) -> (*shape) predicted noise.
      key: PRNG key.
      shape: static (..., d) sample shape.
      zeta: temperature of the DDPM noise (may be traced).
      steps: static number of sampler steps, None = K.
      clip_x0: clip each step's x0-prediction to [-clip, clip] (needs ``clip``).
      clip: bound of the final sample (and of x0-predictions), None = unbounded.

    Returns:
      (*shape) float32 samples x^0.
    """
    shape = tuple(shape)
    num_k = schedule.num_steps
    lead = shape[:-1]
    init_key, loop_key = jax.random.split(key)
    x = jax.random.normal(init_key, shape, jnp.float32)
    do_clip_x0 = clip_x0 and clip is not None

    def predict_x0(x, eps, ab):
        x0 = (x - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)
        return jnp.clip(x0, -clip, clip) if do_clip_x0 else x0

    if steps is None or steps == num_k:
        def ddpm_step(x, inp):
            k, step_key = inp
            eps = eps_fn(x, jnp.full(lead, k, jnp.int32))
            beta, alpha = schedule.betas[k - 1], schedule.alphas[k - 1]
            ab, ab_prev = schedule.alpha_bars[k - 1], schedule.alpha_bars_prev[k - 1]
            if do_clip_x0:
                x0 = predict_x0(x, eps, ab)
                mean = (jnp.sqrt(ab_prev) * beta * x0 + jnp.sqrt(alpha) * (1.0 - ab_prev) * x) \
                    / (1.0 - ab)
            else:
                mean = (x - beta / jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(alpha)
            z = jax.random.normal(step_key, shape, jnp.float32)
            return mean + zeta * schedule.posterior_std[k - 1] * z, None

        ks = jnp.arange(num_k, 0, -1, dtype=jnp.int32)
        x, _ = jax.lax.scan(ddpm_step, x, (ks, jax.random.split(loop_key, num_k)))
    else:
        taus = ddim_timesteps(num_k, steps)
        prevs = np.concatenate([taus[1:], [0]]).astype(np.int32)
        ab_all = jnp.concatenate([jnp.ones((1,), jnp.float32), schedule.alpha_bars])  # [k] = ab_k

        def ddim_step(x, inp):
            k, k_prev = inp
            eps = eps_fn(x, jnp.full(lead, k, jnp.int32))
            ab, ab_prev = ab_all[k], ab_all[k_prev]
            x0 = predict_x0(x, eps, ab)
            if do_clip_x0:  # the noise consistent with the clipped x0
                eps = (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1.0 - ab)
            return jnp.sqrt(ab_prev) * x0 + jnp.sqrt(1.0 - ab_prev) * eps, None

        x, _ = jax.lax.scan(ddim_step, x, (jnp.asarray(taus), jnp.asarray(prevs)))
    return x if clip is None else jnp.clip(x, -clip, clip)


__all__ = ["Schedule", "ddim_timesteps", "noise_prediction_loss", "q_sample", "sample"]
