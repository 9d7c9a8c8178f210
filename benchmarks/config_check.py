"""The matched expert on every distinct configuration of the appendix (all levels, train
and few-shot), per domain: the mixed-omega hand-overs that the same-omega acceptance
(`expert_acceptance.py`) does not cover and that the dataset suite needs. All lanes run
in one program.

  python benchmarks/config_check.py --domains energy --episodes 1 --out /tmp/check  # CPU
  python benchmarks/config_check.py --episodes 100 --out out/benchmarks         # GPU
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

import envs
from experts import suite
from experts.generate import make_episode_runner


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domains", nargs="+", default=list(envs.DOMAINS), choices=envs.DOMAINS)
    p.add_argument("--episodes", type=int, default=1, help="episodes per (domain, config)")
    p.add_argument("--seed", type=int, default=11)
    add_out_arguments(p)
    args = p.parse_args()
    refuse_overwrite(p, args, "config_check.json", "config_check.md")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    configs = list({c.name: c for lv in suite.LEVELS for sp in suite.SPLITS
                    for c in suite.configs(lv, sp)}.values())
    lanes = [(d, c) for d in args.domains for c in configs for _ in range(args.episodes)]
    params = envs.EnvParams(
        sequence=jnp.asarray([envs.parse_sequence(c.sequence) for _, c in lanes], jnp.int32),
        domain=jnp.asarray([envs.parse_domain(d) for d, _ in lanes], jnp.int32),
        omega=jnp.asarray([list(c.omega) for _, c in lanes], jnp.float32))
    t0 = time.perf_counter()
    task = jax.block_until_ready(make_episode_runner(envs.MultiStageEnv())(
        jax.random.split(jax.random.PRNGKey(args.seed), len(lanes)), params, params.omega))
    wall = time.perf_counter() - t0
    done = np.asarray(task.completed).sum(-1).reshape(len(args.domains), len(configs),
                                                      args.episodes)
    rows = [dict(domain=d, config=c.name, all_four=float(np.mean(done[i, j] == 4)),
                 mean_stages=float(np.mean(done[i, j])))
            for i, d in enumerate(args.domains) for j, c in enumerate(configs)]
    record = dict(device=jax.devices()[0].device_kind, env_version=envs.ENV_VERSION,
                  episodes_per_config=args.episodes, seed=args.seed, lanes=len(lanes),
                  wall_s_incl_compile=wall, rows=rows)
    worst = sorted(rows, key=lambda r: r["all_four"])[:5]
    lines = [f"card: {record['device']}; {envs.ENV_VERSION}; {len(configs)} distinct configs x "
             f"{args.episodes} episode(s) per domain, {len(lanes)} lanes in {wall:.0f} s "
             "(incl. compile)", "", "| domain | configs with all four stages in every episode "
             "| lowest rate |", "|---|---:|---:|"]
    for d in args.domains:
        mine = [r for r in rows if r["domain"] == d]
        lines.append(f"| {d} | {sum(r['all_four'] == 1 for r in mine)}/{len(mine)} | "
                     f"{min(r['all_four'] for r in mine):.2f} |")
    lines += ["", "lowest: " + "; ".join(f"{r['domain']} {r['config']} {r['all_four']:.2f}"
                                         for r in worst)]
    publish(args.out, "config_check", record, lines)


if __name__ == "__main__":
    main()
