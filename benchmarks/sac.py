"""Online SAC throughput: env steps per second with the diffusion decoder in the loop,
and the wall time of whole 3e5-step runs, for 1 run and N runs vmapped in one program.

The programs are exactly those of ``duskill-mjx online`` / ``table2`` (duskill_mjx.online,
driven as train.online.run_online drives it):
``num_envs`` MJX envs per run, decisions every h = 10 steps decoded by the full K = 50 step
guided diffusion (DuSkill) or every step by the policy (BC+SAC), SAC updates, and a last
call that evaluates every chunk edge's policy and the start policy at once. The models are freshly
initialized at the paper's sizes (the speed does not depend on the weights; an untrained
policy completes no stage, so evaluation episodes run their full stage budgets, the
slowest case), and the warm-up uses a synthetic trajectory.

  python benchmarks/sac.py --out /tmp/sac_bench                     # GPU
  python benchmarks/sac.py --out /tmp/sac_bench --tiny              # CPU: a smoke test

Reported per (method, runs): compile + warm-up (init), compile + the first training chunk,
each chunk, the last call's evaluation of all eight policies, env steps/s per run and in
all (over the chunks after the first), and the wall time of the whole run (everything from
init to the end of the evaluation, compiles included). The chunk program compiles on a
thread beside init, as ``run_online`` does: the init column overlaps that compile, and the
first chunk's column includes waiting for whatever of it is left.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

import envs
from duskill_base.files import jsonable
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DatasetStack, DeviceDataset, stack_datasets
from duskill_mjx.methods import make_method
from duskill_mjx.methods.bc import BCConfig
from duskill_mjx.online import make_train
from duskill_mjx.online_config import OnlineConfig
from duskill_mjx.online_state import RunInputs
from duskill_mjx.sac import SACConfig
from experts import suite
from train.online import chunk_program_ahead, compiled_programs


def synthetic_demo(horizon: int, t: int = 1000) -> DatasetStack:
    rng = np.random.default_rng(0)
    ds = DeviceDataset(
        observations=jnp.asarray(rng.normal(size=(1, t + 1, envs.OBS_SIZE)), jnp.float32),
        actions=jnp.asarray(np.tanh(rng.normal(size=(1, t, envs.ACTION_SIZE))), jnp.float32),
        valid=jnp.ones((1, t), bool), omega=jnp.full((1, t), 4.0),
        subtask=jnp.zeros((1, t), jnp.int32), stage=jnp.zeros((1, t), jnp.int32),
        lengths=jnp.full((1,), t, jnp.int32))
    return stack_datasets([ds], horizon)


def setup(name: str, runs: int, online: OnlineConfig, model_config):
    """(method, agent, trainer, keys (runs, 2), RunInputs): ``runs`` freshly initialized
    runs of ``name`` on the first Level-3 few-shot target of the speed domain."""
    method = make_method(name, model_config)
    agent = method.online_agent(sample_steps=online.sample_steps)
    trainer = make_train(online, envs.MultiStageEnv(), method, agent,
                         synthetic_demo(method.horizon))
    target = suite.configs("level3", "fewshot")[0]
    params = jax.vmap(method.init)(jax.random.split(jax.random.PRNGKey(0), runs))
    one = envs.make_params(target.sequence, "speed", target.omega)
    inputs = RunInputs(params=params, env_params=jax.tree.map(lambda x: jnp.stack([x] * runs), one),
                       demo_index=jnp.zeros((runs,), jnp.int32))
    return method, agent, trainer, jax.random.split(jax.random.PRNGKey(1), runs), inputs


def bench(name: str, runs: int, online: OnlineConfig, model_config, log=print) -> dict:
    method, agent, trainer, keys, inputs = setup(name, runs, online, model_config)
    sch = trainer.schedule
    init, _ = compiled_programs(trainer)
    t_start = time.perf_counter()
    chunk = chunk_program_ahead(trainer, keys, inputs)  # compiles beside init, as run_online
    state, _ = jax.block_until_ready(init(keys, inputs))
    t_init = time.perf_counter() - t_start
    walls = []
    iters = jnp.int32(sch.iterations_per_chunk)
    for c in range(sch.num_chunks):  # the first call compiles, or waits for, the program
        t0 = time.perf_counter()
        state, m = jax.block_until_ready(chunk()(state, iters))
        walls.append(time.perf_counter() - t0)
        log(f"  {name} x{runs}: chunk {c + 1}/{sch.num_chunks} {walls[-1]:.2f} s, train score "
            f"{float(np.mean(np.asarray(m['train_score']))):.2f}")
    t0 = time.perf_counter()
    state, m = jax.block_until_ready(chunk()(state, jnp.int32(0)))
    t_eval = time.perf_counter() - t0
    log(f"  {name} x{runs}: evaluation of {sch.num_chunks + 2} policies {t_eval:.2f} s, "
        f"mean length {float(np.mean(np.asarray(m['eval_length']))):.0f} steps")
    total = time.perf_counter() - t_start
    # a chunk's time without the compile: the median of the later ones (the first if alone)
    per_chunk = float(np.median(walls[1:])) if len(walls) > 1 else walls[0]
    steps = online.total_env_steps
    return dict(
        method=method.name, runs=runs, num_envs=online.num_envs, horizon=agent.horizon,
        env_steps_per_run=steps,
        decoder_steps=(online.sample_steps or model_config.sample_steps
                       or model_config.diffusion_steps)
        if isinstance(model_config, DuSkillConfig) else None,
        fused_heads=getattr(model_config, "fused_heads", None),
        updates_per_iteration=sch.updates_per_iteration,
        iterations=sch.iterations_per_chunk * sch.num_chunks,
        init_and_warmup_s=t_init, compile_and_first_chunk_s=walls[0], chunk_s=walls,
        chunk_median_s=per_chunk, final_eval_s=t_eval,
        env_steps_per_s_per_run=steps / (per_chunk * sch.num_chunks),
        env_steps_per_s_all_runs=runs * steps / (per_chunk * sch.num_chunks),
        run_wall_s=total,
        # groups 0 .. num_chunks: the chunk edges' policies; the last, the start policy's
        final_eval_score=float(np.mean(np.asarray(m["eval_score"])[:, sch.num_chunks])))


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", nargs="+", default=["duskill", "bc"], choices=["duskill", "bc"])
    p.add_argument("--runs", type=int, nargs="+", default=[1, 3],
                   help="runs vmapped in one program (default 1 and 3)")
    p.add_argument("--env-steps", type=int, default=300_000)
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--chunk-env-steps", type=int, default=50_000)
    p.add_argument("--eval-envs", type=int, default=10)
    p.add_argument("--sample-steps", type=int, default=None,
                   help="decoder sampler steps (default: the full K = 50)")
    p.add_argument("--tiny", action="store_true",
                   help="CPU smoke test: tiny networks, 40 env steps, 20-step episodes")
    p.add_argument("--fuse-heads", type=int, choices=[0, 1], default=None,
                   help="DuSkillConfig.fuse_heads: 1 the eps heads as one batched MLP, 0 two "
                   "calls (default: the config's, fused when the latent sizes are equal)")
    p.add_argument("--cache", default=None,
                   help="JAX's persistent compilation cache in this folder, as the CLI keeps "
                   "one: a second process with the same folder times a run whose programs "
                   "are cached (a rerun, another seed or target of the same shapes)")
    add_out_arguments(p, help="folder for sac.json and sac.md (sac_tiny.* with --tiny)")
    args = p.parse_args()
    tag = "sac_tiny" if args.tiny else "sac"
    refuse_overwrite(p, args, f"{tag}.json", f"{tag}.md")
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    if args.tiny:
        online = OnlineConfig(total_env_steps=40, num_envs=2, chunk_env_steps=20,
                              updates_per_iteration=2, eval_envs=1, max_steps=20,
                              warmup_steps=2, sac=SACConfig(hidden=32, depth=2, batch_size=8))
        configs = {"duskill": DuSkillConfig(hidden=32, depth=2, diffusion_steps=5),
                   "bc": BCConfig(hidden=32, depth=2)}
    else:
        online = OnlineConfig(total_env_steps=args.env_steps, num_envs=args.num_envs,
                              chunk_env_steps=args.chunk_env_steps, eval_envs=args.eval_envs,
                              sample_steps=args.sample_steps)
        fuse = None if args.fuse_heads is None else bool(args.fuse_heads)
        configs = {"duskill": DuSkillConfig(fuse_heads=fuse), "bc": BCConfig()}
    device = jax.devices()[0].device_kind
    print(f"card {device}; {online.total_env_steps} env steps per run, {online.num_envs} envs",
          flush=True)
    rows = []
    for name in args.methods:
        for runs in args.runs:
            rows.append(bench(name, runs, online, configs[name],
                              log=lambda m: print(m, flush=True)))
            r = rows[-1]
            print(f"{r['method']} x{runs}: {r['env_steps_per_s_per_run']:,.0f} env steps/s per "
                  f"run ({r['env_steps_per_s_all_runs']:,.0f} in all), run wall "
                  f"{r['run_wall_s']:.1f} s (compile + warm-up {r['init_and_warmup_s']:.1f} s, "
                  f"compile + first chunk {r['compile_and_first_chunk_s']:.1f} s, chunk "
                  f"{r['chunk_median_s']:.1f} s, evaluation {r['final_eval_s']:.1f} s)",
                  flush=True)
    record = dict(device=device, jax=jax.__version__, tiny=args.tiny, cache=args.cache,
                  online=jsonable(dataclasses.asdict(online)),
                  rows=rows)
    md = [f"Online SAC on {device} (jax {jax.__version__}); {online.total_env_steps:,} env "
          f"steps per run, {online.num_envs} envs per run, evaluation of "
          f"{online.eval_envs} episodes per {online.chunk_env_steps:,} env steps, all in the "
          "last call; the chunk program compiled beside init"
          + (f"; persistent compilation cache {args.cache}." if args.cache else "."),
          "", "| method | runs | env steps/s per run | all runs | compile+warm-up (s) | "
          "compile+first chunk (s) | chunk (s, median) | evaluation (s) | run wall (s) |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['method']} | {r['runs']} | {r['env_steps_per_s_per_run']:,.0f} | "
                  f"{r['env_steps_per_s_all_runs']:,.0f} | {r['init_and_warmup_s']:.1f} | "
                  f"{r['compile_and_first_chunk_s']:.1f} | {r['chunk_median_s']:.1f} | "
                  f"{r['final_eval_s']:.1f} | {r['run_wall_s']:.1f} |")
    publish(args.out, tag, record, md)


if __name__ == "__main__":
    main()
