"""The three domain types and how omega in [0, 8] sets each one.

Every formula here is written out in the README ("Domains"); change both together.
All functions are pure jnp and broadcast over lanes, so a batch mixes domains.

Notation: ``dt`` is the control period (one env step, 0.0125 s by default), ``D`` the
stage's nominal path length in metres, fixed when the stage begins (straight-line
distance from the hand to the sub-task's contact point plus the sub-task's stroke),
and ``x = omega / 8`` in [0, 1].

* speed:  cap v(omega) = v_lo * (v_hi / v_lo) ** x on the hand speed (m/s), and a time
  budget T = T0 + m * D / (v(omega) * dt) steps. The stage counts only if it succeeds
  within T and the hand never moves faster than the cap while it is active.
* energy: capacity C(omega) = e_lo * (e_hi / e_lo) ** x on the stage's energy
  E = sum_t ||d_t - d_{t-1}||^2, the squared accelerations of the drive d, the xyz command
  low-passed with a time constant of tau steps: d_t = d_{t-1} + (a_t[:3] - d_{t-1}) / tau
  (action units). The drive restarts at the stage's first action, d = a[:3], and that
  hand-over is not charged, so the sum starts at the stage's second step. The filter keeps
  i.i.d. action noise from dominating E (it divides its charge by about 120 at tau = 8,
  against the squared raw command changes) and halves a smooth expert profile's cost, so
  the capacities are half of those the raw changes would need. A time budget with the
  nominal speed u(omega) = u_lo * (u_hi / u_lo) ** x. Low omega: little energy and a long
  budget; high omega: much energy, a short budget.
* wind: a force f(omega, t) = F * (omega - 4) / 4 * g(t) newtons along +x on the hand,
  where g(t) = GUSTS[(t // K) mod len(GUSTS)] changes every K env steps (t counts from
  the episode's start). The arm's Cartesian admittance yields to it: the mocap target
  drifts by f / B * dt each step (B in N s/m), besides the force acting on the hand body.
  omega 0 and 8 blow in opposite directions, omega 4 is calm. The stage counts when it
  succeeds within a generous budget (nominal speed w_nom).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs.tasks import DOMAINS, OMEGA_MAX

SPEED, ENERGY, WIND = (DOMAINS.index(n) for n in ("speed", "energy", "wind"))


@dataclasses.dataclass(frozen=True)
class DomainConfig:
    """Constants of the domain formulas (module docstring). Units: m, s, N, env steps."""

    speed_lo: float = 0.10  # m/s, speed cap at omega 0
    speed_hi: float = 0.60  # m/s, speed cap at omega 8
    budget_base: int = 30  # T0: steps granted on top of the path time
    budget_margin: float = 2.0  # m: path time multiplier
    energy_lo: float = 0.01  # capacity at omega 0 (action units^2; 0.02 on raw changes)
    energy_hi: float = 0.36  # capacity at omega 8 (0.72 on raw changes)
    energy_speed_lo: float = 0.10  # m/s, nominal speed of the energy budget at omega 0
    energy_speed_hi: float = 0.60  # m/s, at omega 8
    energy_filter_steps: float = 8.0  # tau: drive time constant, env steps (0.1 s; ours)
    wind_force: float = 8.0  # N, |f| at omega 0 and 8 for a gust factor of 1
    wind_admittance: float = 25.0  # B, N s/m: mocap drift = f / B
    wind_period: int = 25  # K: env steps between gust changes
    wind_gusts: tuple[float, ...] = (1.0, 0.5, 1.5, 0.75, 1.25)
    wind_nominal_speed: float = 0.30  # m/s, for the wind stage's budget

    def __post_init__(self):
        for name in ("speed_lo", "speed_hi", "energy_lo", "energy_hi", "energy_speed_lo",
                     "energy_speed_hi", "wind_admittance", "wind_nominal_speed",
                     "budget_margin"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DomainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.energy_filter_steps >= 1:
            raise ValueError(f"DomainConfig.energy_filter_steps must be >= 1, got "
                             f"{self.energy_filter_steps!r}")
        if self.wind_period < 1 or not self.wind_gusts:
            raise ValueError("DomainConfig.wind_period must be >= 1 and wind_gusts non-empty")
        if self.budget_base < 0:
            raise ValueError(f"DomainConfig.budget_base must be >= 0, got {self.budget_base}")


def _geometric(lo: float, hi: float, omega: jax.Array) -> jax.Array:
    return lo * (hi / lo) ** (omega / OMEGA_MAX)


def speed_cap(cfg: DomainConfig, omega: jax.Array) -> jax.Array:
    """Hand speed cap in m/s of the speed domain."""
    return _geometric(cfg.speed_lo, cfg.speed_hi, omega)


def energy_capacity(cfg: DomainConfig, omega: jax.Array) -> jax.Array:
    """Energy capacity (sum of squared drive accelerations) of the energy domain."""
    return _geometric(cfg.energy_lo, cfg.energy_hi, omega)


def nominal_speed(cfg: DomainConfig, domain: jax.Array, omega: jax.Array) -> jax.Array:
    """The speed (m/s) from which a stage's time budget is computed."""
    return jnp.select(
        [domain == SPEED, domain == ENERGY],
        [speed_cap(cfg, omega), _geometric(cfg.energy_speed_lo, cfg.energy_speed_hi, omega)],
        jnp.asarray(cfg.wind_nominal_speed, jnp.float32),
    )


def time_budget(cfg: DomainConfig, domain: jax.Array, omega: jax.Array,
                path_length: jax.Array, dt: float) -> jax.Array:
    """Stage time budget in env steps: T0 + m * D / (v * dt), int32."""
    v = nominal_speed(cfg, domain, omega)
    steps = cfg.budget_base + cfg.budget_margin * path_length / (v * dt)
    return jnp.ceil(steps).astype(jnp.int32)


def gust(cfg: DomainConfig, t: jax.Array) -> jax.Array:
    """Gust factor g(t) of the wind schedule at env step t."""
    gusts = jnp.asarray(cfg.wind_gusts, jnp.float32)
    return gusts[(t // cfg.wind_period) % len(cfg.wind_gusts)]


def wind_force(cfg: DomainConfig, domain: jax.Array, omega: jax.Array, t: jax.Array) -> jax.Array:
    """Wind force along +x in newtons (0 outside the wind domain)."""
    f = cfg.wind_force * (omega - OMEGA_MAX / 2) / (OMEGA_MAX / 2) * gust(cfg, t)
    return jnp.where(domain == WIND, f, 0.0)
