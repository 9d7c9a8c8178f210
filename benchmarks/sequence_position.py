"""Does a stage fail for its sub-task or for where the sequence puts it? A table cell's
pretrained models, fine-tuned as Table 1 does (3 demonstrations per configuration, the
table's few-shot schedule) on each of the level's training sequences and on each of its
few-shot targets, evaluated and counted by sub-task and position.

Every few-shot target of the paper ends with the door, which no source sequence puts
last, and the door is DuSkill's weakest sub-task at every level (the README's Table-1
readings). The two sets separate the two: if the door completes as often at position 4
of a target as at positions 2 and 3 of the training sequences, the sub-task is what is
hard; if it fails only last, the unseen composition is. A training sequence's 3
demonstrations are its first 3 trajectories in the level's training set (which the
pretraining saw, as it saw every trajectory of those sequences); a target's are its
few-shot set, as in the table. ``--policy prior`` skips the fine-tuning (the priors
themselves as the policy).

    python benchmarks/sequence_position.py --table out/table1 --data out/datasets \
        --method duskill --domain speed --level source --out DIR

writes DIR/sequence_position.md and .json: per set (train, fewshot), sub-task x position,
the share of stages completed and timed out, and the mean stages completed per episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import report  # noqa: E402  (benchmarks/report.py)


def _config_trajectories(traj, config, k: int):
    """The first ``k`` trajectories of ``traj`` whose sequence and omegas are ``config``'s."""
    import numpy as np

    from envs import parse_sequence
    from experts.dataset_format import Trajectories

    seq = np.asarray(parse_sequence(config.sequence))
    mine = np.flatnonzero((traj.sequence == seq).all(-1)
                          & np.isclose(traj.config_omega, config.omega).all(-1))
    if mine.size < k:
        raise ValueError(f"the training set holds {mine.size} trajectories of {config.name}, "
                         f"fewer than {k}")
    return Trajectories(**{f: v[mine[:k]] for f, v in traj.arrays().items()})


def evaluate_sets(table: str, data: str, method_name: str, domain: str, level: str,
                  episodes: int, policy_kind: str = "fewshot", demos: int = 3,
                  repeats: int = 1, seed: int = 0) -> dict:
    """The record (see the module doc): every kept seed, ``repeats`` few-shot runs (other
    keys) per (configuration, seed), ``episodes`` episodes each, both sets in one few-shot
    and one evaluation program. One fine-tuning's outcome varies much (the table cell and
    a run of this script on the same models and targets gave the door 0.88 and 1.00), so
    repeats average over it."""
    import jax
    import numpy as np

    import envs
    from duskill_mjx.data import to_device
    from duskill_mjx.evaluate import EvalConfig, evaluate_runs, stage_breakdown
    from duskill_mjx.fewshot import FewShotConfig
    from duskill_mjx.methods import make_method
    from experts import suite
    from experts.dataset_format import load_dataset
    from train.tables import fit_fewshot_runs, load_models, loaded_code

    method = make_method(method_name)
    params = load_models(table, method_name, domain, level, method)  # leaves (S, ...)
    seeds = jax.tree.leaves(params)[0].shape[0]
    sets = {split: suite.configs(level, split) for split in ("train", "fewshot")}
    train_set = load_dataset(data, domain, level, "train")
    demo_sets = [_config_trajectories(train_set, c, demos) for c in sets["train"]]
    demo_sets += [load_dataset(data, domain, level, "fewshot", c) for c in sets["fewshot"]]
    configs = [(split, c) for split, cs in sets.items() for c in cs]
    runs = [dict(split=split, config=c, seed=s, demo=j, pretrain_run=s)
            for j, (split, c) in enumerate(configs) for s in range(seeds)
            for _ in range(repeats)]
    t0 = time.perf_counter()
    if policy_kind == "fewshot":
        keys = jax.random.split(jax.random.PRNGKey(seed + 1), len(runs))
        source = to_device(train_set)
        run_params, policy, _ = fit_fewshot_runs(method, FewShotConfig(), params, runs,
                                                 demo_sets, [source] * len(runs), keys)
        del source
    elif policy_kind == "prior":
        run_params = jax.tree.map(lambda x: x[np.asarray([r["seed"] for r in runs])], params)
        policy = jax.vmap(method.init_policy)(run_params)  # what the few-shot starts from
    else:
        raise ValueError(f"unknown policy {policy_kind!r}; known: fewshot, prior")
    fewshot_s = time.perf_counter() - t0
    tasks = envs.stack_params([envs.make_params(r["config"].sequence, domain,
                                                list(r["config"].omega)) for r in runs])
    ekeys = jax.random.split(jax.random.PRNGKey(seed + 2), len(runs) * episodes).reshape(
        len(runs), episodes, -1)
    t0 = time.perf_counter()
    final = jax.device_get(evaluate_runs(envs.MultiStageEnv(), method, run_params, policy,
                                         tasks, ekeys, EvalConfig()))
    eval_s = time.perf_counter() - t0
    completed = np.asarray(final.completed).sum(-1)  # (R, E)
    out = {}
    for split, cs in sets.items():
        mine = [i for i, r in enumerate(runs) if r["split"] == split]
        out[split] = dict(
            configs=[c.name for c in cs],
            mean=float(completed[mine].mean()),
            per_config={c.name: float(completed[[i for i in mine if runs[i]["config"] == c]]
                                      .mean()) for c in cs},
            stages=stage_breakdown(final, mine))
    commit, source_digest = loaded_code()
    return dict(table=table, data=data, method=method.name, domain=domain, level=level,
                seeds=seeds, repeats=repeats, episodes_per_run=episodes, seed=seed,
                policy=(f"fine-tuned on {demos} demonstrations per configuration"
                        if policy_kind == "fewshot" else "priors (no few-shot)"),
                fewshot=dataclasses.asdict(FewShotConfig()) if policy_kind == "fewshot" else None,
                sets=out, wall_s=dict(fewshot=fewshot_s, evaluate=eval_s),
                device=jax.devices()[0].device_kind, commit=commit, source=source_digest,
                demos=demos)


def markdown(record: dict) -> list[str]:
    from train.tables import stage_share as share
    lines = [f"{record['method']} {record['domain']}/{record['level']}, {record['policy']}, "
             f"{record['seeds']} seed(s) x {record['repeats']} few-shot run(s) x "
             f"{record['episodes_per_run']} episodes per configuration; share of stages "
             "completed (share timed out).", ""]
    for split, rec in record["sets"].items():
        groups = rec["stages"]["by_subtask_position"]
        cols = [f"{p}" for p in "1234"]
        lines += [f"**{split}** ({len(rec['configs'])} configurations; "
                  f"{rec['mean']:.2f} stages completed per episode)", "",
                  "| sub-task | " + " | ".join(f"position {p}" for p in cols) + " | all |",
                  "|---|" + "---:|" * 5]
        for t, g in rec["stages"]["by_subtask"].items():
            cells = [share(groups[f"{t} {p}"]) if f"{t} {p}" in groups else "" for p in cols]
            lines.append(f"| {t} | " + " | ".join(cells) + f" | {share(g)} |")
        lines.append("")
    lines.append(f"device: {record['device']}; commit: {record['commit']}; source: "
                 f"{record['source']}; few-shot {record['wall_s']['fewshot']:.1f} s, "
                 f"evaluation {record['wall_s']['evaluate']:.1f} s")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--table", required=True, help="a table1 run folder (holds models/)")
    p.add_argument("--data", required=True, help="the dataset root the table ran on")
    p.add_argument("--policy", default="fewshot", choices=("fewshot", "prior"))
    p.add_argument("--method", default="duskill")
    p.add_argument("--domain", default="speed")
    p.add_argument("--level", default="source")
    p.add_argument("--episodes", type=int, default=10, help="episodes per few-shot run")
    p.add_argument("--repeats", type=int, default=3,
                   help="few-shot runs (other keys) per configuration and seed")
    p.add_argument("--seed", type=int, default=0)
    report.add_out_arguments(p, help="folder for sequence_position.md and .json")
    args = p.parse_args(argv)
    report.require_positive(p, args, "episodes", "repeats")
    report.refuse_overwrite(p, args, "sequence_position.md", "sequence_position.json")
    from envs.tasks import parse_domain
    from experts.suite import parse_level

    try:
        parse_domain(args.domain)
        parse_level(args.level)
        record = evaluate_sets(args.table, args.data, args.method, args.domain, args.level,
                               args.episodes, args.policy, repeats=args.repeats,
                               seed=args.seed)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    report.publish(args.out, "sequence_position", record, markdown(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
