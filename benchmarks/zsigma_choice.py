"""Does a fine-tuned DuSkill policy choose the domain-variant embedding of its target's
domain?

A linear probe (multinomial logistic regression, scikit-learn) learns the omega class
from z_sigma, the posterior mean of q_sigma on windows of the level's training set (as
the embeddings report's probe). At the states of the few-shot target's own trajectories
(every window start of ``--windows`` h-step windows that stay in one stage), the
fine-tuned policy's deterministic choice of z_sigma (pi_sigma at pi_rho's mean) and the
prior's (p_sigma at p_rho's mean) are read by the probe: the share of states where the
probe's omega is the stage's true omega, per run (seed), for the policy and for the
prior. A policy that adapted its domain-variant embedding to the target scores above the
prior; one that kept the source domain's scores as the prior does. Nothing is simulated.

  python benchmarks/zsigma_choice.py --fewshot out/fs --out out/benchmarks

``--fewshot`` is a ``duskill-mjx fewshot`` folder of DuSkill policies.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from report import add_out_arguments, publish, refuse_overwrite  # benchmarks/report.py

OUT_NAME = "zsigma_choice"


def omega_choice(z_train, omega_train, chosen: dict, omega_true, *, seed: int = 0) -> dict:
    """The probe's reading of chosen embeddings.

    Args:
      z_train: (M, L) embeddings with known omega classes ``omega_train`` (M,) int.
      chosen: {name: (K, L) embeddings chosen at K states}.
      omega_true: (K,) int, the true omega class at those states.
    Returns:
      {"train_accuracy": the probe on its own training points, "chance": the share of
      the most frequent true class, name: {"accuracy": share of the K states where the
      probe reads the true class, "predicted": (K,) classes as a list}} .
    """
    from sklearn.linear_model import LogisticRegression

    z_train, omega_train = np.asarray(z_train, np.float64), np.asarray(omega_train)
    truth = np.asarray(omega_true)
    if np.unique(omega_train).size < 2:
        raise ValueError("omega_choice: the training embeddings hold one omega class only")
    mean, std = z_train.mean(0), z_train.std(0) + 1e-8
    probe = LogisticRegression(max_iter=2000, random_state=seed)
    probe.fit((z_train - mean) / std, omega_train)
    out = {"train_accuracy": float(probe.score((z_train - mean) / std, omega_train)),
           "chance": float(np.max(np.bincount(truth)) / truth.size)}
    for name, z in chosen.items():
        pred = probe.predict((np.asarray(z, np.float64) - mean) / std)
        out[name] = {"accuracy": float(np.mean(pred == truth)), "predicted": pred.tolist()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fewshot", required=True, help="a `duskill-mjx fewshot` folder (DuSkill)")
    p.add_argument("--windows", type=int, default=2000,
                   help="training-set windows for the probe (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="window draw (default %(default)s)")
    add_out_arguments(p, default="out/benchmarks")
    args = p.parse_args(argv)
    if args.windows < 2:
        p.error(f"--windows must be >= 2, got {args.windows}")
    path = os.path.join(args.fewshot, "fewshot.json")
    if not os.path.isfile(path):
        p.error(f"--fewshot {args.fewshot!r}: no fewshot.json (not a `duskill-mjx fewshot` "
                "folder)")
    refuse_overwrite(p, args, f"{OUT_NAME}.json", f"{OUT_NAME}.md")
    with open(path) as f:
        rec = json.load(f)
    if rec.get("method") != "DuSkill":
        p.error(f"--fewshot {args.fewshot!r}: its policies are {rec.get('method')!r}'s; the "
                "embedding choice is DuSkill's")

    from duskill_mjx.data import to_device
    from duskill_mjx.duskill import make_duskill
    from duskill_mjx.methods.duskill import init_duskill_policy, make_duskill_skill_model
    from duskill_mjx.probes import window_labels
    from experts.manifest import load_dataset
    from train.checkpoints import restore_tree
    from train.embeddings import sample_windows
    from train.pretrain import load_pretrained

    method, params, _ = load_pretrained(rec["checkpoint"], rec.get("checkpoint_step"))
    model = make_duskill(method.config)
    # the deterministic choice [z_rho, z_sigma]: pi_sigma (p_sigma) at pi_rho's (p_rho's) mean
    choose = make_duskill_skill_model(method.config, model).mode_policy
    encode = jax.jit(model.encode)
    h, lr = method.config.horizon, method.config.latent_rho
    runs = int(rec["runs"])
    demos = to_device(load_dataset(rec["data"], rec["domain"], rec["level"], "fewshot",
                                   rec["target"]))
    one = jax.eval_shape(method.init_policy, jax.tree.map(lambda x: x[0], params), demos, demos)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct((runs,) + x.shape, x.dtype), one)
    policy = restore_tree(os.path.join(args.fewshot, "policy"), abstract, "few-shot policy")
    train = to_device(load_dataset(rec["data"], rec["domain"], rec["level"], "train"))
    k_train, k_target, k_enc = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    _, _, obs_w, act_w, om_w, st_w = sample_windows(train, h, args.windows, k_train)
    _, om_label, keep = window_labels(np.asarray(st_w), np.asarray(om_w))
    # the target's states: every window start of its trajectories that stays in one stage
    _, _, t_obs, _, t_om, t_st = sample_windows(demos, h, 10 ** 6, k_target)
    _, t_label, t_keep = window_labels(np.asarray(t_st), np.asarray(t_om))
    if not t_keep.any():
        p.error(f"--fewshot {args.fewshot!r}: its target's trajectories have no window of "
                f"{h} steps inside one stage")
    states = jnp.asarray(np.asarray(t_obs)[t_keep, 0])
    rows = []
    for r in range(runs):
        pr = jax.tree.map(lambda x: x[r], params)
        enc = encode(pr, obs_w, act_w, om_w, k_enc)
        z_train = np.asarray(enc.q_sigma.mean)[keep]
        pol = choose(jax.tree.map(lambda x: x[r], policy), pr, states)[..., lr:]
        prior = choose(init_duskill_policy(pr), pr, states)[..., lr:]
        res = omega_choice(z_train, om_label[keep], {"policy": pol, "prior": prior},
                           t_label[t_keep], seed=args.seed)
        rows.append({"run": r, "probe_train_accuracy": res["train_accuracy"],
                     "chance": res["chance"], "policy": res["policy"]["accuracy"],
                     "prior": res["prior"]["accuracy"], "states": int(t_keep.sum())})
    lines = [f"# z_sigma chosen at the target's states: {rec['domain']} {rec['level']} "
             f"{rec['target']}", "",
             f"Few-shot folder `{args.fewshot}` (pretraining `{rec['checkpoint']}`): the share "
             "of the target's states where a probe trained on the level's posteriors reads "
             "the stage's true omega from the chosen z_sigma.", "",
             "| run | policy | prior | chance | probe on its training windows | states |",
             "|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {w['run']} | {w['policy']:.2f} | {w['prior']:.2f} | {w['chance']:.2f} "
              f"| {w['probe_train_accuracy']:.2f} | {w['states']} |" for w in rows]
    publish(args.out, OUT_NAME, {"fewshot": args.fewshot, "domain": rec["domain"],
                                 "level": rec["level"], "target": rec["target"],
                                 "device": jax.devices()[0].device_kind, "runs": rows}, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
