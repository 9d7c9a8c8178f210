"""Env steps per second of the batched MJX env under random actions.

Every lane draws its own sequence, domain and omega (per-lane domains), actions are
uniform in [-1, 1]; the env steps inside ``jit(lax.scan(vmap(step)))``. Next to it, in
the same run, the single-thread C MuJoCo rate of the same MJCF and physics settings.

  python benchmarks/env_throughput.py --batch 1024 4096 16384 32768 --out results/

Writes ``env_throughput.json`` and ``env_throughput.md`` (table) into --out.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

import envs
from duskill_base import xla


def random_params(key: jax.Array, n: int) -> envs.EnvParams:
    k1, k2, k3 = jax.random.split(key, 3)
    seq = jax.vmap(lambda k: jax.random.permutation(k, 4))(jax.random.split(k1, n))
    dom = jax.random.randint(k2, (n,), 0, 3)
    omega = jax.random.choice(k3, jnp.arange(0.0, 9.0, 2.0), (n, 4))
    return envs.EnvParams(sequence=seq.astype(jnp.int32), domain=dom.astype(jnp.int32),
                          omega=omega.astype(jnp.float32))


def mjx_rate(env: envs.MultiStageEnv, batch: int, steps: int, repeats: int) -> dict:
    params = random_params(jax.random.PRNGKey(1), batch)
    reset = xla.jit(jax.vmap(env.reset_with_params))

    @xla.jit
    def rollout(state, key):
        def body(carry, _):
            s, k = carry
            k, sub = jax.random.split(k)
            a = jax.random.uniform(sub, (batch, envs.ACTION_SIZE), minval=-1.0, maxval=1.0)
            return (jax.vmap(env.step)(s, a), k), None

        (state, _), _ = jax.lax.scan(body, (state, key), None, length=steps)
        return state

    state = reset(jax.random.split(jax.random.PRNGKey(0), batch), params)
    t0 = time.perf_counter()
    out = jax.block_until_ready(rollout(state, jax.random.PRNGKey(2)))
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(rollout(out, jax.random.PRNGKey(3 + r)))
        times.append(time.perf_counter() - t0)
    best = min(times)
    nonfinite = float(jnp.mean(out.pipeline_state.task.nonfinite))
    return dict(batch=batch, steps=steps, compile_and_first_s=compile_s, best_s=best,
                env_steps_per_s=batch * steps / best,
                physics_steps_per_s=batch * steps * env.config.n_substeps / best,
                nonfinite_fraction=nonfinite)


def c_mujoco_rate(config: envs.EnvConfig, steps: int) -> float:
    """Single-thread C MuJoCo env steps/s: the hand's mocap moves by random actions, same
    substeps.

    The steps run in C through ``mujoco.rollout`` with one MjData (one thread). A Python
    loop of ``mj_step`` calls, as before 2026-12-17, ends in the same state but is about
    1.4 times slower on this small model (9,600 against 13,600 env steps/s, means of three
    runs of 5,000 steps on this project's 2-core CPU, env v5), which overstated MJX's ratio
    to C MuJoCo. The mocap target depends on the actions alone (clipped to the hand's box),
    so it is computed beforehand and fed as an open-loop control.
    """
    from mujoco import rollout

    env = envs.MultiStageEnv(config=config)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env._qpos0)
    mujoco.mj_forward(m, d)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 4))
    low, high = np.asarray(config.hand_low), np.asarray(config.hand_high)
    hid = env._ids.mocap_hand
    mocap = d.mocap_pos.copy()
    mocap_seq = np.empty((steps,) + mocap.shape)
    for i, a in enumerate(actions):
        mocap[hid] = np.clip(mocap[hid] + a[:3] * config.action_scale, low, high)
        mocap_seq[i] = mocap
    ctrl = np.stack([actions[:, 3], -actions[:, 3]], axis=1)
    # one row per physics step, in mjtState order: ctrl, then mocap_pos
    control = np.repeat(np.concatenate([ctrl, mocap_seq.reshape(steps, -1)], axis=1),
                        config.n_substeps, axis=0)[None]
    spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(m, full))
    mujoco.mj_getState(m, d, state, full)
    t0 = time.perf_counter()
    rollout.rollout(m, d, state[None], control, control_spec=spec)
    return steps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[1024, 4096, 16384, 32768])
    p.add_argument("--steps", type=int, default=100, help="env steps per timed rollout")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iterations", type=int, default=None, help="override solver iterations")
    p.add_argument("--substeps", type=int, default=None,
                   help="override physics steps per env step (timestep scales to keep 12.5 ms)")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args()
    if any(b < 1 for b in args.batch) or args.steps < 1 or args.repeats < 1:
        p.error("--batch, --steps and --repeats must be >= 1")

    base = envs.default_config()
    overrides = {}
    if args.iterations:
        overrides["solver_iterations"] = args.iterations
    if args.substeps:
        overrides.update(n_substeps=args.substeps, timestep=base.dt / args.substeps)
    config = envs.EnvConfig(**{**base.__dict__, **overrides})
    tag = f"it{config.solver_iterations}_sub{config.n_substeps}"
    refuse_overwrite(p, args, f"env_throughput_{tag}.json", f"env_throughput_{tag}.md")
    env = envs.MultiStageEnv(config=config)
    device = jax.devices()[0]
    c_rate = c_mujoco_rate(config, 5000)
    rows = []
    for b in args.batch:
        r = mjx_rate(env, b, args.steps, args.repeats)
        r["ratio_to_c_mujoco"] = r["env_steps_per_s"] / c_rate
        rows.append(r)
        print(json.dumps(r), flush=True)
    record = dict(
        device=str(device), device_kind=getattr(device, "device_kind", "?"),
        jax=jax.__version__, mujoco=mujoco.__version__, env_version=envs.ENV_VERSION,
        host=platform.node(), timestep=config.timestep, n_substeps=config.n_substeps,
        solver_iterations=config.solver_iterations, ls_iterations=config.ls_iterations,
        c_mujoco_env_steps_per_s=c_rate, results=rows,
    )
    lines = [f"card: {record['device_kind']}; physics {config.n_substeps} x "
             f"{config.timestep * 1000:.3f} ms, Newton {config.solver_iterations} iterations; "
             f"C MuJoCo single thread: {c_rate:,.0f} env steps/s", "",
             "| batch | env steps/s | physics steps/s | ratio to C MuJoCo | compile+first (s) |",
             "|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['batch']} | {r['env_steps_per_s']:,.0f} | {r['physics_steps_per_s']:,.0f} "
                     f"| {r['ratio_to_c_mujoco']:.1f} | {r['compile_and_first_s']:.1f} |")
    publish(args.out, f"env_throughput_{tag}", record, lines)


if __name__ == "__main__":
    main()
