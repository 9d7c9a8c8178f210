"""How much step-to-step action noise each domain tolerates: the matched scripted expert
with i.i.d. Gaussian noise of std ``sigma`` (action units) added to its xyz action.

A learned policy is the expert plus an imitation error. A diffusion decoder draws every
action afresh from x^K ~ N(0, I), so part of that error is independent from one step to
the next. This script measures, per domain and omega, the mean stages completed under
such noise, and for the energy domain the energy each stage used against its capacity
(v3's energy ``sum_t |a_t - a_t-1|^2`` charged i.i.d. noise ``6 sigma^2`` per step,
however good the mean action was; v4 measures the low-passed drive).

``--noise executed``: the expert's rate limit starts from the noisy action the env
received, so the noise accumulates in its commands (a random walk the filter does not
remove). ``--noise output``: the expert's own command sequence stays noise-free and the
noise is only added to what the env receives, as for a policy that draws each action
afresh around a good mean.

  python benchmarks/jitter_tolerance.py --episodes 1 --out /tmp/jitter              # CPU
  python benchmarks/jitter_tolerance.py --episodes 20 --out benchmarks/results      # GPU
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import domains as dom
from experts.generate import map_lanes, run_until_done, step_unless_done
from experts.scripted import expert_action
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

SEQUENCE = "puck-drawer-door-button"  # a source sequence of the appendix


def make_runner(env: envs.MultiStageEnv, max_steps: int, chunk: int = 50):
    """jit(keys (B, 2), params (B lanes), sigma (B,)) -> final TaskState of each lane."""

    def one_lane(key, params, sigma, fed_back):
        def step(carry, _):
            s, k, clean_prev = carry
            k, sub = jax.random.split(k)
            task = s.pipeline_state.task
            belief = task.replace(prev_action=jnp.where(fed_back, task.prev_action, clean_prev))
            clean = expert_action(s.obs, belief, env.config)
            noise = sigma * jax.random.normal(sub, (3,))
            a = clean.at[:3].set(jnp.clip(clean[:3] + noise, -1.0, 1.0))
            return (step_unless_done(env, s, a), k, clean), None

        k0, k1 = jax.random.split(key)
        init = (env.reset_with_params(k0, params), k1, jnp.zeros(4, jnp.float32))
        s = run_until_done(step, init, max_steps, chunk, state_of=lambda c: c[0])[0]
        return s.pipeline_state.task

    return envs.jit(lambda keys, params, sigma, fed_back: map_lanes(
        one_lane, (keys, params, sigma, fed_back)))


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domains", nargs="+", default=list(envs.DOMAINS), choices=envs.DOMAINS)
    p.add_argument("--omegas", type=float, nargs="+", default=[0.0, 4.0, 8.0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02, 0.05])
    p.add_argument("--noise", nargs="+", default=["executed", "output"],
                   choices=["executed", "output"], help="see above")
    p.add_argument("--episodes", type=int, default=1, help="episodes per cell")
    p.add_argument("--seed", type=int, default=5)
    add_out_arguments(p)
    args = p.parse_args()
    refuse_overwrite(p, args, "jitter_tolerance.json", "jitter_tolerance.md")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    for o in args.omegas:
        if not 0.0 <= o <= 8.0:
            p.error(f"--omegas: {o!r} is outside [0, 8]")
    for s in args.sigmas:
        if s < 0:
            p.error(f"--sigmas: {s!r} is negative")
    env = envs.MultiStageEnv()
    cells = [(d, o, s, m) for m in args.noise for d in args.domains for o in args.omegas
             for s in args.sigmas]
    lanes = [c for c in cells for _ in range(args.episodes)]
    seq = envs.parse_sequence(SEQUENCE)
    params = envs.EnvParams(
        sequence=jnp.asarray([seq] * len(lanes), jnp.int32),
        domain=jnp.asarray([envs.parse_domain(c[0]) for c in lanes], jnp.int32),
        omega=jnp.asarray([[c[1]] * 4 for c in lanes], jnp.float32))
    sigma = jnp.asarray([c[2] for c in lanes], jnp.float32)
    fed_back = jnp.asarray([c[3] == "executed" for c in lanes])
    keys = jax.random.split(jax.random.PRNGKey(args.seed), len(lanes))
    t0 = time.perf_counter()
    task = jax.block_until_ready(make_runner(env, env.episode_length)(keys, params, sigma,
                                                                    fed_back))
    wall = time.perf_counter() - t0
    n = args.episodes
    completed = np.asarray(task.completed).reshape(len(cells), n, 4)
    success = np.asarray(task.success).reshape(len(cells), n, 4)
    energy = np.asarray(task.energy).reshape(len(cells), n, 4)
    steps = np.asarray(task.steps).reshape(len(cells), n, 4)
    budgets = np.asarray(task.budgets).reshape(len(cells), n, 4)
    rows = []
    for c, (d, o, s, m) in enumerate(cells):
        cap = float(dom.energy_capacity(env.config.domain, jnp.float32(o)))
        rows.append(dict(
            noise=m, domain=d, omega=o, sigma=s, stages_completed=float(completed[c].sum(-1).mean()),
            stages_reached=float(success[c].sum(-1).mean()),
            # over the stages that started (steps > 0): a stage never reached would read 0
            steps_over_budget=float(np.mean((steps[c] / np.maximum(budgets[c], 1))[steps[c] > 0]))
            if np.any(steps[c] > 0) else float("nan"),
            energy_over_capacity=float(np.mean(energy[c] / cap)) if d == "energy" else None))
    record = dict(device=jax.devices()[0].device_kind, env_version=envs.ENV_VERSION,
                  sequence=SEQUENCE, episodes_per_cell=n, seed=args.seed, lanes=len(lanes),
                  wall_s_incl_compile=wall, rows=rows)
    lines = [f"card: {record['device']}; {envs.ENV_VERSION}; {SEQUENCE}, the same omega in "
             f"every stage; {n} episode(s) per cell, {len(lanes)} lanes in {wall:.0f} s "
             "(incl. compile). Columns: mean stages completed (within the domain's "
             "constraint) / reached (the sub-task succeeded) / a started stage's steps "
             "over its budget / for energy, a stage's energy over its capacity.", "",
             "| noise | domain | omega | sigma | completed | reached | steps / budget | "
             "energy / capacity |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        e = "" if r["energy_over_capacity"] is None else f"{r['energy_over_capacity']:.2f}"
        lines.append(f"| {r['noise']} | {r['domain']} | {r['omega']:g} | {r['sigma']:g} | "
                     f"{r['stages_completed']:.2f} | {r['stages_reached']:.2f} | "
                     f"{r['steps_over_budget']:.2f} | {e} |")
    publish(args.out, "jitter_tolerance", record, lines)


if __name__ == "__main__":
    main()
