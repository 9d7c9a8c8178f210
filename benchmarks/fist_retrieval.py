"""How good are FIST*'s retrieved futures? A pretrained FIST* model kept by a table run,
its retrieval bank built from the level's source datasets as Table 1 builds it, and the
states of every few-shot demonstration of the level (every h steps, where s_{t+h}
exists): the future retrieved for s_t against the demo's own s_{t+h}.

Per target: the hand-position error of the retrieved future (m), how often its active
sub-task is the demo's, the same two for the stored state nearest by raw L2 in
observation space (the distance a learned one should beat), and the decoder's action
error over the window, sum over h steps and action dims of the squared error (L_rec's
scale), with z the prior's mean given the retrieved future, given the demo's own
future, and given the raw-L2 one.

  python benchmarks/fist_retrieval.py --table out/table1 --data out/datasets \\
      --domain speed --level source --out benchmarks/results/cpu_checks/fist_retrieval
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from duskill_mjx.data import to_device
from duskill_mjx.methods import make_method
from duskill_mjx.methods.fist import FISTConfig, make_fist
from envs import OBS_SLICES
from experts import suite
from experts.dataset_format import load_dataset
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py
from train.tables import load_models, models_info

HAND, ACTIVE = OBS_SLICES["hand"], OBS_SLICES["active_subtask"]


def h_step_starts(traj, h: int):
    """(trajectory (P,), step (P,)) of every h-th step t of every trajectory with an
    s_{t+h} (t + h <= length)."""
    t_max = traj.actions.shape[1]
    steps = np.arange(0, t_max - h + 1, h)
    rows, cols = np.nonzero(steps[None, :] <= np.asarray(traj.lengths)[:, None] - h)
    return rows, steps[cols]


def demo_windows(traj, h: int):
    """(s_t (P, S), obs windows (P, h, S), actions (P, h, A), own s_{t+h} (P, S)) at
    :func:`h_step_starts`."""
    rows, t = h_step_starts(traj, h)
    window = t[:, None] + np.arange(h)
    return (traj.observations[rows, t], traj.observations[rows[:, None], window],
            traj.actions[rows[:, None], window], traj.observations[rows, t + h])


def nearest_rows(queries, stored):
    """(Q,) index of the row of ``stored`` (M, S) nearest to each query (Q, S) by squared
    L2, without the (Q, M, S) difference array."""
    q, m = np.asarray(queries, np.float64), np.asarray(stored, np.float64)
    d = (q * q).sum(-1)[:, None] - 2.0 * q @ m.T + (m * m).sum(-1)[None, :]
    return np.argmin(d, axis=1)


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", required=True, help="a table run's --out, with FIST*'s models")
    p.add_argument("--data", required=True, help="the datasets it ran on")
    p.add_argument("--domain", default="speed")
    p.add_argument("--level", default="source")
    p.add_argument("--seed-index", type=int, default=0, help="which of the cell's seeds")
    p.add_argument("--name", default="fist_retrieval", help="output file name")
    add_out_arguments(p, default="benchmarks/results")
    args = p.parse_args()
    refuse_overwrite(p, args, f"{args.name}.json", f"{args.name}.md")
    # the config the models were trained with (models kept before FISTConfig.negatives
    # existed were trained as "batch")
    kept = models_info(args.table, "fist*", args.domain, args.level)
    if kept is None:
        p.error(f"no FIST* models for {args.domain}/{args.level} in {args.table}")
    config = FISTConfig(**{"negatives": "batch", **kept["identity"]["config"]})
    negatives = config.negatives
    method = make_method("fist*", config)
    fist = make_fist(config)
    models = load_models(args.table, "fist*", args.domain, args.level, method)
    seeds = jax.tree.leaves(models)[0].shape[0]
    if not 0 <= args.seed_index < seeds:
        p.error(f"--seed-index {args.seed_index} is outside the cell's {seeds} seed(s)")
    params = jax.tree.map(lambda x: x[args.seed_index], models)
    h = config.horizon
    source = load_dataset(args.data, args.domain, args.level, "train")
    bank = jax.jit(fist.build_bank)(params, to_device(source))
    rows, t = h_step_starts(source, h)
    raw_states, raw_futures = source.observations[rows, t], source.observations[rows, t + h]
    retrieve = jax.jit(fist.retrieve)

    @jax.jit
    def action_error(obs, actions, s_t, future):
        z = fist.prior(params, s_t, future).mean  # (P, L)
        pred = fist.skill.decode_window(params, obs, z)
        return jnp.mean(jnp.sum((jnp.clip(pred, -1.0, 1.0) - actions) ** 2, axis=(-2, -1)))

    subtask = lambda x: np.where(x[:, ACTIVE].sum(-1) > 0, np.argmax(x[:, ACTIVE], -1), -1)
    table_rows, record = [], {"table": os.path.abspath(args.table), "domain": args.domain,
                              "level": args.level, "seed_index": args.seed_index,
                              "negatives": negatives, "identity": kept["identity"],
                              "bank_valid": int(np.asarray(bank["valid"]).sum()),
                              "device": jax.devices()[0].device_kind, "targets": {}}
    for target in suite.configs(args.level, "fewshot"):
        demos = load_dataset(args.data, args.domain, args.level, "fewshot", target)
        s_t, obs, actions, own = demo_windows(demos, h)
        got = np.asarray(retrieve(params, bank, jnp.asarray(s_t))[0])
        raw = raw_futures[nearest_rows(s_t, raw_states)]
        err = lambda f: float(np.mean(np.linalg.norm(f[:, HAND] - own[:, HAND], axis=-1)))
        agree = lambda f: float(np.mean(subtask(f) == subtask(own)))
        act = lambda f: float(action_error(obs, actions, jnp.asarray(s_t), jnp.asarray(f)))
        r = dict(states=len(s_t), hand_err=err(got), subtask_agree=agree(got),
                 raw_hand_err=err(raw), raw_subtask_agree=agree(raw),
                 action_err_retrieved=act(got), action_err_own=act(own),
                 action_err_raw=act(raw))
        record["targets"][target.name] = r
        table_rows.append(f"| {target.name} | {r['states']} | {r['hand_err']:.3f} | "
                          f"{r['subtask_agree']:.2f} | {r['raw_hand_err']:.3f} | "
                          f"{r['raw_subtask_agree']:.2f} | {r['action_err_retrieved']:.4f} | "
                          f"{r['action_err_own']:.4f} | {r['action_err_raw']:.4f} |")
    lines = [f"FIST* retrieval, {args.domain} / {args.level} (pretrained with negatives="
             f"{negatives!r}; models of {args.table}, seed {args.seed_index}; "
             f"bank of {record['bank_valid']} states; {record['device']})", "",
             "| target | states | hand err (m) | sub-task agree | raw-L2 hand err | raw-L2 agree "
             "| action err, retrieved | own future | raw-L2 |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|", *table_rows]
    publish(args.out, args.name, record, lines)


if __name__ == "__main__":
    main()
