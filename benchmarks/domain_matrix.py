"""Domain-shift matrix of the scripted expert: expert for omega i run in omega j.

For each domain type and i, j in {0, 2, 4, 6, 8} (all four stages at that omega),
``--episodes`` randomized episodes over the paper's source sequences; reports the mean
stages completed (0..4). The diagonal is the matched expert's success. Writes
domain_matrix.json and .md, and the heat map domain_matrix.png with a PDF beside it
(:func:`train.plots.domain_matrix_figure`, from the JSON record).

  python benchmarks/domain_matrix.py --episodes 32 --out out/benchmarks
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

import envs
from experts.generate import make_episode_runner
from train.plots import domain_matrix_figure, save_figure

SOURCE_SEQUENCES = (
    "puck-door-button-drawer", "puck-drawer-door-button", "drawer-puck-door-button",
    "drawer-door-puck-button", "button-puck-door-drawer", "button-door-puck-drawer",
)
OMEGAS = (0.0, 2.0, 4.0, 6.0, 8.0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=32, help="episodes per (domain, i, j) cell")
    p.add_argument("--domains", nargs="+", default=list(envs.DOMAINS), choices=envs.DOMAINS)
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args()
    refuse_overwrite(p, args, "domain_matrix.json", "domain_matrix.md", "domain_matrix.png",
                     "domain_matrix.pdf")
    env = envs.MultiStageEnv()
    cfg = env.config
    ids = [envs.parse_domain(d) for d in args.domains]
    cells = list(itertools.product(ids, range(len(OMEGAS)), range(len(OMEGAS))))
    lanes = [(d, i, j, e) for d, i, j in cells for e in range(args.episodes)]
    seqs = [envs.parse_sequence(SOURCE_SEQUENCES[e % len(SOURCE_SEQUENCES)]) for *_, e in lanes]
    params = envs.EnvParams(
        sequence=jnp.asarray(seqs, jnp.int32),
        domain=jnp.asarray([d for d, *_ in lanes], jnp.int32),
        omega=jnp.asarray([[OMEGAS[j]] * 4 for _, _, j, _ in lanes], jnp.float32))
    expert_omega = jnp.asarray([[OMEGAS[i]] * 4 for _, i, _, _ in lanes], jnp.float32)
    n = len(lanes)

    run = make_episode_runner(env)
    t0 = time.perf_counter()
    task = jax.block_until_ready(run(jax.random.split(jax.random.PRNGKey(0), n), params,
                                     expert_omega))
    wall = time.perf_counter() - t0
    completed = np.asarray(task.completed).sum(-1)
    success = np.asarray(task.success).sum(-1)
    out = {"device": jax.devices()[0].device_kind, "env_version": envs.ENV_VERSION,
           "episodes_per_cell": args.episodes, "lanes": n, "wall_s_incl_compile": wall,
           "omegas": OMEGAS, "matrices": {}}
    lines = [f"card: {out['device']}; {envs.ENV_VERSION}; {args.episodes} episodes per cell, "
             f"{n} lanes x {cfg.episode_length} steps in {wall:.1f} s (incl. compile)"]
    for d in ids:
        name = envs.DOMAINS[d]
        mat = np.zeros((5, 5))
        suc = np.zeros((5, 5))
        for i, j in itertools.product(range(5), range(5)):
            idx = [k for k, (dd, ii, jj, _) in enumerate(lanes) if (dd, ii, jj) == (d, i, j)]
            mat[i, j] = completed[idx].mean()
            suc[i, j] = success[idx].mean()
        out["matrices"][name] = {"stages_completed": mat.tolist(), "stages_reached": suc.tolist()}
        lines += ["", f"{name}: mean stages completed (rows: expert omega, cols: domain omega)",
                  "| expert \\ env | " + " | ".join(f"{o:g}" for o in OMEGAS) + " |",
                  "|---|" + "---:|" * 5]
        for i in range(5):
            lines.append(f"| {OMEGAS[i]:g} | " + " | ".join(f"{mat[i, j]:.2f}" for j in range(5)) + " |")
    os.makedirs(args.out, exist_ok=True)
    save_figure(domain_matrix_figure(out), os.path.join(args.out, "domain_matrix.png"))
    publish(args.out, "domain_matrix", out, lines)


if __name__ == "__main__":
    main()
