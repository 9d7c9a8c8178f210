"""A learned DuSkill policy's energy stages under the current energy measure and under
v3's (raw command changes), on the same model: the check behind env v4.

Pretrains DuSkill on a dataset folder's energy training set, fine-tunes it on each of
the level's few-shot targets and evaluates every policy in two envs that differ only in
the energy measure: the current one, and v3's (``energy_filter_steps = 1``: the drive is
the raw command, with v3's capacities 0.02 to 0.72). Reports the stages completed and
why the others failed (:func:`duskill_mjx.evaluate.stage_outcomes`).

  duskill-mjx datasets --domains energy --levels source --train-per-config 5 \\
      --fewshot-per-config 3 --spare-per-config 0 --out /tmp/energy_data
  python benchmarks/energy_measure.py --data /tmp/energy_data --steps 5000 --out /tmp/em  # CPU
  python benchmarks/energy_measure.py --data out/datasets --out benchmarks/results        # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

import envs
from duskill_mjx.data import stack_datasets, to_device
from duskill_mjx.evaluate import EvalConfig, evaluate_runs, stage_outcomes, summarize_outcomes
from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import make_method
from envs import domains as dom
from experts import suite
from experts.dataset_format import load_dataset
from train.pretrain import PretrainConfig, pretrain
from train.tables import fit_fewshot_runs
from report import add_out_arguments, publish, refuse_overwrite, require_positive  # benchmarks/report.py

MEASURES = {
    "current": dom.DomainConfig(),
    "v3": dom.DomainConfig(energy_filter_steps=1.0, energy_lo=0.02, energy_hi=0.72),
}


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder with energy datasets")
    p.add_argument("--level", default="source", choices=suite.LEVELS)
    p.add_argument("--steps", type=int, default=100_000, help="pretraining steps")
    p.add_argument("--fewshot-steps", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--episodes", type=int, default=4, help="per target, seed and measure")
    add_out_arguments(p)
    args = p.parse_args()
    refuse_overwrite(p, args, "energy_measure.json", "energy_measure.md")
    require_positive(p, args, "steps", "fewshot_steps", "seeds", "episodes")
    t0 = time.perf_counter()
    method = make_method("duskill")
    try:  # every dataset before any work: a missing or tampered file fails here, named
        train = load_dataset(args.data, "energy", args.level, "train")
        targets = suite.configs(args.level, "fewshot")
        demos = [load_dataset(args.data, "energy", args.level, "fewshot", t) for t in targets]
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    chunk = min(5000, args.steps)
    if args.steps % chunk:
        p.error(f"--steps must be a multiple of {chunk}")
    state, _ = pretrain(method, stack_datasets([train], method.horizon),
                        PretrainConfig(steps=args.steps, chunk=chunk, seeds=args.seeds))
    params = state.params  # (seeds, ...)
    runs = [dict(demo=j, pretrain_run=s) for j in range(len(targets)) for s in range(args.seeds)]
    run_params, policy, _ = fit_fewshot_runs(
        method, FewShotConfig(steps=args.fewshot_steps), params, runs, demos,
        [to_device(train)] * len(runs), jax.random.split(jax.random.PRNGKey(1), len(runs)))
    tasks = envs.stack_params([envs.make_params(targets[r["demo"]].sequence, "energy",
                                                list(targets[r["demo"]].omega)) for r in runs])
    ekeys = jax.random.split(jax.random.PRNGKey(2), len(runs) * args.episodes).reshape(
        len(runs), args.episodes, 2)
    rows = []
    for name, dcfg in MEASURES.items():
        env = envs.MultiStageEnv(config=dataclasses.replace(envs.EnvConfig(), domain=dcfg))
        final = evaluate_runs(env, method, run_params, policy, tasks, ekeys, EvalConfig())
        o = summarize_outcomes(stage_outcomes(final, dcfg), energy=True)
        rows.append(dict(
            measure=name, completed=float(np.asarray(final.completed).sum(-1).mean()),
            reached=o["reached"], over_capacity=o["over_constraint"], timed_out=o["timed_out"],
            energy_over_capacity_median=o["energy_over_capacity_median"]))
    wall = time.perf_counter() - t0
    record = dict(device=jax.devices()[0].device_kind, env_version=envs.ENV_VERSION,
                  level=args.level, pretrain_steps=args.steps, fewshot_steps=args.fewshot_steps,
                  seeds=args.seeds, episodes_per_target_and_seed=args.episodes,
                  targets=[t.name for t in targets], wall_s=wall, rows=rows)
    lines = [f"card: {record['device']}; DuSkill, energy {args.level}, {args.steps} pretraining "
             f"steps, {args.fewshot_steps} few-shot steps, {args.seeds} seed(s), "
             f"{len(targets)} targets x {args.episodes} episodes; {wall:.0f} s. Per episode: "
             "stages completed / reached / reached but over the capacity / timed out; the "
             "median energy of an ended stage over its capacity.", "",
             "| energy measure | completed | reached | over capacity | timed out | energy / capacity |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        e = r["energy_over_capacity_median"]
        lines.append(f"| {r['measure']} | {r['completed']:.2f} | {r['reached']:.2f} | "
                     f"{r['over_capacity']:.2f} | {r['timed_out']:.2f} | "
                     f"{'' if e is None else f'{e:.2f}'} |")
    publish(args.out, "energy_measure", record, lines)


if __name__ == "__main__":
    main()
