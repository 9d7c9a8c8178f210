"""How far the online warm-up takes DuSkill's high-level policy from the priors, for
several ``SACConfig.warmup_kl`` weights: the check behind that setting.

Pretrains DuSkill on the speed domain's training set of ``--level`` (1 seed), then warms
the policy up exactly as ``train.online.make_train`` does (``OnlineConfig``'s warm-up
steps and learning rate, L_rec + weight x KL(pi || prior) at each window's first state)
on the single first trajectory of the level's first few-shot target, once per weight
(vmapped, same key). Reports, per weight, at 256 windows' first states of that
trajectory: the final L_rec, KL(pi || prior) (the quantity SAC's temperature tunes
towards ``target_kl``), and pi_rho's mean log-std and mean |mean shift| in prior stds
beside the prior's, i.e. whether the distance comes from a narrowed spread or a moved
mean.

  duskill-mjx datasets --domains speed --levels source --train-per-config 1 \\
      --fewshot-per-config 1 --spare-per-config 0 --out /tmp/speed_data
  python benchmarks/warmup_spread.py --data /tmp/speed_data --steps 3000 --out /tmp/ws  # CPU
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from duskill_mjx.data import stack_datasets, to_device
from duskill_mjx.duskill import make_duskill
from duskill_mjx.fewshot import make_fewshot_fit
from duskill_mjx.methods import make_method
from experts import suite
from experts.dataset_format import load_dataset
from train.online import OnlineConfig, online_agent, warmup_config, warmup_regularizer
from train.pretrain import PretrainConfig, pretrain
from report import add_out_arguments, publish, refuse_overwrite, require_positive  # benchmarks/report.py


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder with speed datasets")
    p.add_argument("--level", default="source", choices=suite.LEVELS)
    p.add_argument("--steps", type=int, default=100_000, help="pretraining steps")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.001, 0.01, 0.1, 1.0],
                   help="warmup_kl values")
    add_out_arguments(p)
    args = p.parse_args()
    refuse_overwrite(p, args, "warmup_spread.json", "warmup_spread.md")
    require_positive(p, args, "steps")
    bad = [w for w in args.weights if not (np.isfinite(w) and w >= 0)]
    if bad:
        p.error(f"--weights must be finite and >= 0, got {bad[0]}")
    t0 = time.perf_counter()
    target = suite.configs(args.level, "fewshot")[0]
    try:  # every dataset before any work: a missing or tampered file fails here, named
        train = load_dataset(args.data, "speed", args.level, "train")
        demo = load_dataset(args.data, "speed", args.level, "fewshot", target)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    chunk = min(5000, args.steps)
    if args.steps % chunk:
        p.error(f"--steps must be a multiple of {chunk}")
    method = make_method("duskill")
    online = OnlineConfig()
    agent = online_agent("duskill", method, online)
    state, _ = pretrain(method, stack_datasets([to_device(train)], method.horizon),
                        PretrainConfig(steps=args.steps, chunk=chunk, seeds=1))
    params = jax.tree.map(lambda x: x[0], state.params)
    pretrain_s = time.perf_counter() - t0

    demos = stack_datasets([jax.tree.map(lambda x: x[:1], to_device(demo))], method.horizon)
    regularizer = warmup_regularizer(agent)
    fit = make_fewshot_fit(method, demos, warmup_config(online, method), regularizer)
    start = method.init_policy(params, None, None)
    obs = demos.sample(jnp.int32(0), jax.random.PRNGKey(5), 256).obs[:, 0, :]  # (256, S)
    prior_rho = make_duskill(method.config).modules["prior_rho"]

    def one(weight):
        policy, trace = fit(params, start, jnp.int32(0), jax.random.PRNGKey(1), weight)
        pi, p0 = (prior_rho.apply({"params": q}, obs) for q in (policy["pi_rho"],
                                                                params["prior_rho"]))
        return dict(rec=jnp.mean(trace["rec"][-100:]),
                    kl=jnp.mean(regularizer(policy, params, obs, jax.random.PRNGKey(2))),
                    pi_log_std=jnp.mean(pi.log_std), prior_log_std=jnp.mean(p0.log_std),
                    mean_shift=jnp.mean(jnp.abs(pi.mean - p0.mean) * jnp.exp(-p0.log_std)))

    t1 = time.perf_counter()
    out = jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(args.weights, jnp.float32)))
    warm_s = time.perf_counter() - t1
    rows = [dict(warmup_kl=w, **{k: float(v[i]) for k, v in out.items()})
            for i, w in enumerate(args.weights)]
    record = dict(device=jax.devices()[0].device_kind, env_version=envs.ENV_VERSION,
                  level=args.level, target=target.name, pretrain_steps=args.steps,
                  warmup_steps=online.warmup_steps, wall_s=dict(pretrain=pretrain_s,
                                                                warmup=warm_s), rows=rows)
    lines = [f"card: {record['device']}; DuSkill, speed {args.level}, {args.steps} pretraining "
             f"steps (1 seed, {len(train.lengths)} training trajectories), warm-up of "
             f"{online.warmup_steps} steps on one trajectory of {target.name}; "
             f"{pretrain_s:.0f} s + {warm_s:.0f} s. At 256 windows' first states of that "
             "trajectory: the last 100 steps' L_rec, KL(pi || prior) in nats, pi_rho's and "
             "the prior's mean log-std, and pi_rho's mean |mean - prior mean| in prior stds.",
             "", "| warmup_kl | L_rec | KL to prior | pi_rho log-std | prior log-std | "
             "mean shift |", "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['warmup_kl']:g} | {r['rec']:.3f} | {r['kl']:.1f} | "
                     f"{r['pi_log_std']:.2f} | {r['prior_log_std']:.2f} | "
                     f"{r['mean_shift']:.2f} |")
    publish(args.out, "warmup_spread", record, lines)


if __name__ == "__main__":
    main()
