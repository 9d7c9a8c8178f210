"""Domain-shift matrix of the scripted expert: expert for omega i run in omega j.

For each domain type and i, j in {0, 2, 4, 6, 8} (all four stages at that omega),
``--episodes`` randomized episodes over the paper's source sequences; reports the mean
stages completed (0..4). The diagonal is the matched expert's success.

  python benchmarks/domain_matrix.py --episodes 32 --out benchmarks/results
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

SOURCE_SEQUENCES = (
    "puck-door-button-drawer", "puck-drawer-door-button", "drawer-puck-door-button",
    "drawer-door-puck-button", "button-puck-door-drawer", "button-door-puck-drawer",
)
OMEGAS = (0.0, 2.0, 4.0, 6.0, 8.0)


def heatmap(matrices: dict, path: str, device: str, cell: int = 56) -> None:
    """One heat map per domain (rows: expert omega, columns: domain omega), 0..4 stages."""
    from PIL import Image, ImageDraw

    n = len(OMEGAS)
    pad, top = 40, 40
    width = len(matrices) * (n * cell + 2 * pad)
    img = Image.new("RGB", (width, n * cell + top + pad + 20), "white")
    draw = ImageDraw.Draw(img)
    for m_i, (name, mat) in enumerate(matrices.items()):
        x0 = m_i * (n * cell + 2 * pad) + pad
        draw.text((x0, 8), f"{name}: stages completed", fill="black")
        for i, j in itertools.product(range(n), range(n)):
            v = float(mat[i, j]) / 4.0
            color = (int(255 * (1 - v)), int(90 + 140 * v), int(255 * (1 - v) * 0.6 + 60 * v))
            box = [x0 + j * cell, top + i * cell, x0 + (j + 1) * cell - 2, top + (i + 1) * cell - 2]
            draw.rectangle(box, fill=color)
            draw.text((box[0] + 12, box[1] + cell // 2 - 6), f"{mat[i, j]:.2f}", fill="black")
        for k, o in enumerate(OMEGAS):
            draw.text((x0 + k * cell + cell // 2 - 4, top + n * cell + 2), f"{o:g}", fill="black")
            draw.text((x0 - 14, top + k * cell + cell // 2 - 6), f"{o:g}", fill="black")
        draw.text((x0, top + n * cell + 16), "domain omega ->  (rows: expert omega)", fill="black")
    draw.text((4, img.height - 12), device, fill="gray")
    img.save(path)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=32, help="episodes per (domain, i, j) cell")
    p.add_argument("--domains", nargs="+", default=list(envs.DOMAINS), choices=envs.DOMAINS)
    add_out_arguments(p, default="benchmarks/results")
    args = p.parse_args()
    refuse_overwrite(p, args, "domain_matrix.json", "domain_matrix.md", "domain_matrix.png")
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
    heatmap({n: np.asarray(m["stages_completed"]) for n, m in out["matrices"].items()},
            os.path.join(args.out, "domain_matrix.png"), out["device"])
    publish(args.out, "domain_matrix", out, lines)


if __name__ == "__main__":
    main()
