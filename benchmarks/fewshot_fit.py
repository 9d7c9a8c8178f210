"""What does few-shot fine-tuning fit, with one demonstration and with more?

From a pretraining run's models (every seed), the method's few-shot policy is fine-tuned
on the first k trajectories of one target's few-shot set, for each ``--trajectories`` k,
exactly as ``duskill-mjx fewshot`` fine-tunes it (:func:`duskill_mjx.fewshot.make_fewshot_fit`,
the same schedule), every k and seed in one program. Every ``--every`` steps it records:

* ``train_loss``: the few-shot loss over the last ``--every`` steps' training batches;
* ``held_loss``: the few-shot loss on ``--windows`` windows of the set's last
  ``--held-out`` trajectories, which no k trains on (the same windows and noise at every
  point, so the curve moves with the policy alone): how well the fit generalizes to
  demonstrations of the same target it has not seen;
* for DuSkill, the policy's log-std at those windows' first states (pi_rho's, and pi_sigma's
  at pi_rho's mean, every latent dimension): its mean, and the share of dimensions within
  0.5 of the floor (the config's ``log_std_min``).

Every method whose few-shot policy starts from its pretrained parameters alone (all but
FIST*, whose retrieval bank needs the source dataset). A held-out loss that turns up while
the training loss falls is the fit learning its few trajectories rather than the target;
the step where it is least is what early stopping would choose. Nothing is simulated.

  python benchmarks/fewshot_fit.py --checkpoint out/pretrain --data D --domain speed \\
      --level level3 --trajectories 1 3 --held-out 1 --out out/benchmarks

``--data`` must hold at least max(k) + ``--held-out`` trajectories of the target (e.g. a
``duskill-mjx datasets --splits fewshot --fewshot-per-config 20`` root, as the few-shot
curve's).
"""

from __future__ import annotations

import argparse
import os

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

OUT_NAME = "fewshot_fit"
FLOOR_MARGIN = 0.5  # log-std within this of the floor counts as at the floor


def duskill_log_std(method):
    """For DuSkill: ``log_std(policy, params, obs (M, S)) -> (M, Z)``, the policy's
    per-dimension log-std (pi_rho at s, pi_sigma at pi_rho's mean); None for another
    method. The policy has the priors' layout, so these are the skill model's
    ``prior_moments`` with the policy in the priors' place."""
    if method.name != "DuSkill":
        return None
    from duskill_mjx.methods.duskill import make_duskill_skill_model, merge_policy

    moments = make_duskill_skill_model(method.config).prior_moments

    def log_std(policy, params, obs):
        return jnp.log(moments(merge_policy(params, policy), obs)[1])

    return log_std


def make_probe(method, held, key, log_std=None, floor=None):
    """``probe(policy, params) -> dict of () arrays``: the few-shot loss on the held-out
    Window ``held`` (its noise from ``key``, the same every time) and, with ``log_std``,
    the policy's mean log-std and share at ``floor`` (+ FLOOR_MARGIN) at its first states."""

    def probe(policy, params):
        loss, _ = method.fewshot_loss(policy, params, held, key)
        out = {"held_loss": loss}
        if log_std is not None:
            ls = log_std(policy, params, held.obs[:, 0])
            out["log_std_mean"] = jnp.mean(ls)
            out["log_std_at_floor"] = jnp.mean((ls <= floor + FLOOR_MARGIN).astype(jnp.float32))
        return out

    return probe


def fit_curves(method, params, sets, held_set, config, every: int, windows: int, key):
    """The probe's curves for every set and seed.

    Args:
      params: pretrained parameters, leading axis R (seeds).
      sets: Trajectories to fine-tune on, one per k; held_set: the held-out Trajectories.
      config: the FewShotConfig; every: steps between probes; windows: held-out windows.
    Returns {k_index: {name: (R, P) array}} with P = steps // every, ``train_loss`` the
    mean training loss of each probe's ``every`` steps.
    """
    from duskill_mjx.data import stack_datasets
    from duskill_mjx.fewshot import make_fewshot_fit

    R = jax.tree.leaves(params)[0].shape[0]
    demos = stack_datasets(sets, method.horizon)
    k_held, k_noise, k_fit = jax.random.split(key, 3)
    held = stack_datasets([held_set], method.horizon).sample(jnp.int32(0), k_held, windows)
    log_std = duskill_log_std(method)
    floor = getattr(method.config, "log_std_min", None)
    init_policy = jax.jit(method.init_policy)

    # the sets and the held-out windows are arguments, not constants of the program
    @jax.jit
    def run(demos, held, params, policy, index, keys):
        fit = make_fewshot_fit(method, demos, config, every=every,
                               probe=make_probe(method, held, k_noise, log_std, floor))

        def one(p, pol, i, k):
            _, trace = fit(p, pol, i, k)
            out = dict(trace["probe"])
            out["train_loss"] = jnp.mean(trace["loss"].reshape(-1, every), axis=1)
            return out

        return jax.vmap(one)(params, policy, index, keys)

    n = len(sets)
    runs = [(i, r) for i in range(n) for r in range(R)]
    pick = lambda r: jax.tree.map(lambda x: x[r], params)  # noqa: E731
    policy = jax.tree.map(lambda *x: jnp.stack(x), *[init_policy(pick(r)) for _, r in runs])
    run_params = jax.tree.map(lambda x: x[jnp.asarray([r for _, r in runs])], params)
    index = jnp.asarray([i for i, _ in runs], jnp.int32)
    keys = jax.vmap(lambda j: jax.random.fold_in(k_fit, j))(jnp.arange(len(runs)))
    out = jax.tree.map(np.asarray, run(demos, held, run_params, policy, index, keys))
    return {i: {name: v[i * R:(i + 1) * R] for name, v in out.items()} for i in range(n)}


def summarize(curves: dict, ks, every: int) -> tuple[dict, list[str]]:
    """The record and the table lines of :func:`fit_curves`' output."""
    record, lines = {}, []
    names = sorted(next(iter(curves.values())))
    header = "| k | step | " + " | ".join(names) + " |"
    lines += [header, "|" + "---:|" * (len(names) + 2)]
    for i, k in enumerate(ks):
        c = curves[i]
        P = c["train_loss"].shape[1]
        steps = [every * (j + 1) for j in range(P)]
        held = c["held_loss"].mean(0)
        best = int(np.argmin(held))
        record[str(k)] = dict(steps=steps, best_step=steps[best],
                              held_loss_best=float(held[best]),
                              held_loss_last=float(held[-1]),
                              **{name: {"mean": c[name].mean(0).tolist(),
                                        "per_seed": c[name].tolist()} for name in names})
        for j in range(P):
            mark = " (least held-out)" if j == best else ""
            lines.append(f"| {k} | {steps[j]}{mark} | "
                         + " | ".join(f"{c[name][:, j].mean():.4g}" for name in names) + " |")
    return record, lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_model_arguments(p, level="level3",
                        checkpoint_help="a `duskill-mjx pretrain` run folder or its "
                                        "checkpoints folder",
                        data_help="dataset root with the target's few-shot set",
                        target_help="few-shot config name (default: the level's first)")
    p.add_argument("--trajectories", type=int, nargs="+", default=[1, 3],
                   help="k: fine-tune on the first k trajectories (default 1 3)")
    p.add_argument("--held-out", type=int, default=1,
                   help="the set's last trajectories held out (default %(default)s)")
    p.add_argument("--steps", type=int, default=2000, help="few-shot steps (default 2000)")
    p.add_argument("--every", type=int, default=100, help="steps between probes (default 100)")
    p.add_argument("--windows", type=int, default=512, help="held-out windows (default 512)")
    p.add_argument("--seed", type=int, default=0, help="default %(default)s")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args(argv)
    require_positive(p, args, "held_out", "steps", "every", "windows")
    if min(args.trajectories) < 1:
        p.error(f"--trajectories must be >= 1 each, got {args.trajectories}")
    if args.steps % args.every:
        p.error(f"--every {args.every} must divide --steps {args.steps}")
    refuse_overwrite(p, args, f"{OUT_NAME}.json", f"{OUT_NAME}.md")

    from duskill_mjx.fewshot import FewShotConfig
    from experts import suite
    from experts.dataset_format import Trajectories

    target = args.target or suite.configs(args.level, "fewshot")[0].name
    full = load_dataset_of(p, args, "fewshot", target)
    n, need = full.num_trajectories, max(args.trajectories) + args.held_out
    if need > n:
        p.error(f"--trajectories {max(args.trajectories)} + --held-out {args.held_out} need "
                f"{need} trajectories; {target}'s few-shot set in {args.data!r} has {n}")
    method, params, meta = load_checkpoint(p, args)
    if method.name.startswith("FIST"):
        p.error(f"--checkpoint {args.checkpoint!r}: a {method.name} run, whose policy needs "
                "the source dataset's retrieval bank; this probe fits the others")
    arrays = full.arrays()
    take = lambda idx: Trajectories(**{f: v[idx] for f, v in arrays.items()})  # noqa: E731
    sets = [take(slice(0, k)) for k in args.trajectories]
    held_set = take(slice(n - args.held_out, n))
    config = FewShotConfig(steps=args.steps, batch_size=method.config.batch_size)
    curves = fit_curves(method, params, sets, held_set, config, args.every, args.windows,
                        jax.random.PRNGKey(args.seed))
    record, lines = summarize(curves, args.trajectories, args.every)
    seeds = jax.tree.leaves(params)[0].shape[0]
    summary = dict(device=jax.devices()[0].device_kind, method=method.name,
                   checkpoint=os.path.abspath(meta["checkpoint"]), data=os.path.abspath(args.data),
                   domain=args.domain, level=args.level, target=target, seeds=seeds,
                   held_out=args.held_out, windows=args.windows, steps=args.steps,
                   every=args.every, curves=record)
    head = [f"{method.name} on {target} ({args.domain}/{args.level}), {seeds} seeds, card "
            f"{summary['device']}: few-shot fit on the first k trajectories, held-out loss on "
            f"{args.windows} windows of the last {args.held_out}; means over seeds", ""]
    publish(args.out, OUT_NAME, summary, head + lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
