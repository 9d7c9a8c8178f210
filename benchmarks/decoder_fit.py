"""Do DuSkill's decoded skills track the demonstrations? Reconstruction per sub-task, and
what the sampler's steps cost.

On ``--windows`` h-step windows of a dataset (the level's training set, or one target's
few-shot set) that stay inside one stage, each window's skill is the encoder's posterior
means (z_rho, z_sigma of q at the window, as pretraining encodes it); the guided diffusion
decoder then makes an action at every recorded state of the window from that skill, and
the squared error against the recorded action is averaged per sub-task (teacher-forced:
the states are the demonstration's, so errors do not compound). Beside it, per sub-task,
the error of the sub-task's mean recorded action (a decoder that read neither state nor
skill), so a ratio below 1 is what the decoder explains. Each ``--sample-steps`` value is
one sampler (the config's K-step DDPM, or a DDIM of fewer steps), with the seconds one
decode of all the windows' steps takes after compiling. Every seed of the run. Nothing is
simulated.

  python benchmarks/decoder_fit.py --checkpoint out/pretrain --data D --domain speed \\
      --level source --sample-steps 50 10 --out out/benchmarks
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import (  # benchmarks/report.py
    add_model_arguments,
    add_out_arguments,
    load_checkpoint,
    load_dataset_of,
    publish,
    refuse_overwrite,
    require_positive,
)

OUT_NAME = "decoder_fit"


def reconstruction(decoded, actions, subtask) -> dict:
    """Per sub-task action errors.

    Args:
      decoded, actions: (M, h, A) decoded and recorded actions of M windows.
      subtask: (M,) int, each window's sub-task.
    Returns {sub-task id: {"mse": mean squared error of ``decoded``, "baseline": that of
    the sub-task's mean recorded action, "ratio": mse / baseline (nan for a zero baseline),
    "windows": count}}.
    """
    decoded, actions = np.asarray(decoded, np.float64), np.asarray(actions, np.float64)
    out = {}
    for s in np.unique(subtask):
        m = subtask == s
        mse = float(np.mean(np.sum((decoded[m] - actions[m]) ** 2, axis=-1)))
        mean = actions[m].reshape(-1, actions.shape[-1]).mean(0)
        base = float(np.mean(np.sum((actions[m] - mean) ** 2, axis=-1)))
        out[int(s)] = dict(mse=mse, baseline=base, ratio=mse / base if base > 0 else float("nan"),
                           windows=int(m.sum()))
    return out


def make_decode(model, steps: int):
    """A jitted ``decode(params, obs (M, h, S), z_rho (M, Lr), z_sigma (M, Ls), key) -> (M, h,
    A)``: the decoder's action at every step's state from the window's skill."""

    @jax.jit
    def decode(params, obs, z_rho, z_sigma, key):
        h = obs.shape[1]
        tile = lambda z: jnp.broadcast_to(z[:, None], z.shape[:1] + (h,) + z.shape[1:])  # noqa: E731
        return model.decode(params, obs, tile(z_rho), tile(z_sigma), key, steps=steps)

    return decode


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_model_arguments(p, level="source",
                        checkpoint_help="a `duskill-mjx pretrain` run folder (DuSkill) or its "
                                        "checkpoints folder",
                        data_help="dataset root",
                        target_help="a few-shot config name: its few-shot set (default: the "
                                    "level's training set)")
    p.add_argument("--windows", type=int, default=2000, help="default %(default)s")
    p.add_argument("--sample-steps", type=int, nargs="+", default=[50, 10],
                   help="sampler steps, each a run (default 50 10; 50 is the config's DDPM)")
    p.add_argument("--seed", type=int, default=0, help="default %(default)s")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args(argv)
    require_positive(p, args, "windows")
    if min(args.sample_steps) < 1:
        p.error(f"--sample-steps must be >= 1 each, got {args.sample_steps}")
    refuse_overwrite(p, args, f"{OUT_NAME}.json", f"{OUT_NAME}.md")

    from duskill_mjx.data import to_device
    from duskill_mjx.duskill import make_duskill
    from duskill_mjx.probes import window_labels
    from train.embeddings import sample_windows

    split = "fewshot" if args.target else "train"
    data = load_dataset_of(p, args, split, args.target or None)
    method, params, meta = load_checkpoint(p, args)
    if method.name != "DuSkill":
        p.error(f"--checkpoint {args.checkpoint!r}: a {method.name} run; the decoder measured "
                "here is DuSkill's")
    K = method.config.diffusion_steps
    if max(args.sample_steps) > K:
        p.error(f"--sample-steps {max(args.sample_steps)} exceeds the config's {K} diffusion "
                "steps")
    model = make_duskill(method.config)
    h = method.config.horizon
    k_win, k_enc, k_dec = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    _, _, obs, act, om, st = sample_windows(to_device(data), h, args.windows, k_win)
    sub, _, keep = window_labels(np.asarray(st), np.asarray(om))
    if not keep.any():
        p.error(f"--data {args.data!r}: no window of {h} steps inside one stage")
    obs, act, om = obs[keep], act[keep], om[keep]
    sub = sub[keep]
    encode = jax.jit(model.encode)
    seeds = jax.tree.leaves(params)[0].shape[0]
    runs = []
    for steps in args.sample_steps:
        decode = make_decode(model, steps)
        per_seed, seconds = [], []
        for r in range(seeds):
            pr = jax.tree.map(lambda x: x[r], params)
            enc = encode(pr, obs, act, om, k_enc)
            z_rho, z_sigma = enc.q_rho.mean, enc.q_sigma.mean
            decode(pr, obs, z_rho, z_sigma, k_dec).block_until_ready()  # compile
            t0 = time.perf_counter()
            out = decode(pr, obs, z_rho, z_sigma, k_dec).block_until_ready()
            seconds.append(time.perf_counter() - t0)
            per_seed.append(reconstruction(out, act, sub))
        runs.append(dict(sample_steps=steps, seconds_per_decode=float(np.mean(seconds)),
                         per_seed=per_seed))
    from envs.tasks import SUBTASKS

    lines = [f"DuSkill decoder on {int(keep.sum())} windows of {args.domain}/{args.level} "
             f"{split}{' ' + args.target if args.target else ''}, {seeds} seeds, card "
             f"{jax.devices()[0].device_kind}: squared action error per step, mean over "
             "seeds (baseline: the sub-task's mean action)", "",
             "| sampler steps | sub-task | windows | mse | baseline | ratio | s per decode |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for run in runs:
        for s in sorted(run["per_seed"][0]):
            vals = [ps[s] for ps in run["per_seed"]]
            label = SUBTASKS[s]
            lines.append(f"| {run['sample_steps']} | {label} | {vals[0]['windows']} | "
                         f"{np.mean([v['mse'] for v in vals]):.4g} | "
                         f"{np.mean([v['baseline'] for v in vals]):.4g} | "
                         f"{np.mean([v['ratio'] for v in vals]):.3f} | "
                         f"{run['seconds_per_decode']:.3g} |")
    summary = dict(device=jax.devices()[0].device_kind, checkpoint=os.path.abspath(
        meta["checkpoint"]), data=os.path.abspath(args.data), domain=args.domain,
        level=args.level, split=split, target=args.target or None,
        windows=int(keep.sum()), seeds=seeds, runs=[
            {**r, "per_seed": [{str(k): v for k, v in ps.items()} for ps in r["per_seed"]]}
            for r in runs])
    publish(args.out, OUT_NAME, summary, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
