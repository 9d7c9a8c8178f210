"""Acceptance of the scripted expert: matched expert, 100 episodes per cell.

Cells: every domain x omega in {0, 2, 4, 6, 8} (all four stages at that omega) x every
sequence the paper's appendix names. Reports, per cell, the fraction of episodes in
which the expert completed all four stages under the constraint (target >= 0.95) and
the mean stages completed; all cells run as lanes of one program.

  python benchmarks/expert_acceptance.py --episodes 100 --out out/benchmarks
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

import envs
from experts import suite
from experts.generate import make_episode_runner

OMEGAS = (0.0, 2.0, 4.0, 6.0, 8.0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100, help="episodes per cell")
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--domains", nargs="+", default=list(envs.DOMAINS), choices=envs.DOMAINS)
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args()
    refuse_overwrite(p, args, "expert_acceptance.json", "expert_acceptance.md")
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    env = envs.MultiStageEnv()
    seqs = suite.all_sequences()
    ids = [envs.parse_domain(d) for d in args.domains]
    cells = list(itertools.product(ids, range(len(OMEGAS)), range(len(seqs))))
    lanes = [c for c in cells for _ in range(args.episodes)]
    params = envs.EnvParams(
        sequence=jnp.asarray([envs.parse_sequence(seqs[s]) for _, _, s in lanes], jnp.int32),
        domain=jnp.asarray([d for d, _, _ in lanes], jnp.int32),
        omega=jnp.asarray([[OMEGAS[o]] * 4 for _, o, _ in lanes], jnp.float32))
    run = make_episode_runner(env)
    t0 = time.perf_counter()
    task = jax.block_until_ready(run(jax.random.split(jax.random.PRNGKey(0), len(lanes)),
                                     params, params.omega))
    wall = time.perf_counter() - t0
    completed = np.asarray(task.completed).sum(-1).reshape(len(cells), args.episodes)
    rows = []
    for (d, o, s), c in zip(cells, completed):
        rows.append(dict(domain=envs.DOMAINS[d], omega=OMEGAS[o], sequence=seqs[s],
                         all_four=float(np.mean(c == 4)), mean_stages=float(np.mean(c))))
    failing = [r for r in rows if r["all_four"] < args.target]
    record = dict(device=jax.devices()[0].device_kind, episodes_per_cell=args.episodes,
                  lanes=len(lanes), wall_s_incl_compile=wall, target=args.target,
                  cells=rows, failing=failing)
    lines = [f"card: {record['device']}; {args.episodes} episodes per cell, {len(lanes)} lanes "
             f"in {wall:.1f} s (incl. compile); {len(rows) - len(failing)}/{len(rows)} cells "
             f">= {args.target:.0%} of episodes with all four stages", "",
             "| domain | omega | worst sequence | its rate | mean rate |", "|---|---:|---|---:|---:|"]
    for d, o in itertools.product(args.domains, OMEGAS):
        group = [r for r in rows if r["domain"] == d and r["omega"] == o]
        worst = min(group, key=lambda r: r["all_four"])
        lines.append(f"| {d} | {o:g} | {worst['sequence']} | {worst['all_four']:.2f} | "
                     f"{np.mean([r['all_four'] for r in group]):.2f} |")
    publish(args.out, "expert_acceptance", record, lines)


if __name__ == "__main__":
    main()
