"""Do an online run's critics rank latents (actions) as the returns they lead to do?

The actor follows the critics' gradient in u, so what matters is whether Q orders the
actions *at one state* as their returns do; a correlation over rows of different states
mostly measures whether Q knows which states are good. Two measures, per run:

1. **Branches from saved states** (``within_g``, ``within_soft``): at each training
   env's state when the run ended, K latents (the policy's mode, K/2 - 1 of its samples and
   K/2 samples of the policy before the warm-up: the prior, or BC's policy), each rolled
   out ``--rollouts`` M times in copies of that env (the first decision with the latent,
   then the run's policy, sampled afresh in every rollout) to the episode's end (or
   ``--decisions``); the mean realized discounted return G_i of each latent's M rollouts,
   and Spearman(Q(s, s+, u_i), G_i) across the K latents at that state, averaged over
   states (:func:`within_state_spearman`). ``g`` is the return of the replayed rewards,
   ``g_soft`` subtracts the policy's clamped, alpha-weighted KL at every later decision:
   the soft return the critics are trained towards. No state value enters, so critics
   that know V(s) but nothing of the latents score about 0. **Its ceiling**
   (``g_reliability``, :func:`rollout_reliability`): the later decisions' sampling makes
   one rollout's G a noisy draw of E[G | s, u_i], so even exact critics score below 1; the
   split-half reliability of the M-rollout means says how far G can rank the latents at
   all (near 0: the returns cannot tell the latents apart, and measure 1 says nothing of
   the critics).
2. **Replayed rows** (``replay_adv``): for the rows whose episode truly terminated inside
   the buffer, Spearman(A, G - V(s)) with A = Q(s, s+, u_D) - V(s), V(s) the mean min-Q of
   ``--value-samples`` policy samples and G the row's realized discounted return. Taking
   V(s) off G removes the state's value from both sides, as far as V is right (a wrong V
   leaks the state's value back in: measure 1 does not depend on it). ``replay_q``,
   Spearman(Q, G) over the same rows, is printed beside it for contrast: it is high for
   critics that only know V(s). ``mean_q`` and ``mean_g``, the rows' mean Q and mean G,
   show whether the values have caught up with the returns (a lagging critic's mean Q
   is far under mean G).

tests/test_sac.py checks both on synthetic data whose answer is known. The rows were
collected by every policy the run had, the branches follow the final one.

  python benchmarks/critic_check.py --data D --out /tmp/cc_run --method duskill \\
      --level level3 --seeds 3 --check-out /tmp/cc

It takes ``duskill-mjx online``'s arguments and builds the run as that command does; if
that run has finished in ``--out`` (its ``result.json`` exists), it loads its final
checkpoint from a temporary copy of the folder (the run's records stay as they are);
otherwise it trains the run there first (``duskill-mjx online``'s work and record).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
from report import publish, refuse_overwrite, require_positive  # benchmarks/report.py


def episode_returns(obs, next_obs, reward, terminal, lanes: int, discount: float):
    """Realized discounted returns of replay rows laid out iteration-major.

    Args:
      obs, next_obs: (N, S) rows' observations; reward, terminal: (N,); N a multiple of
        ``lanes``, row i * lanes + e being lane e's row of iteration i.
    Returns:
      (G (N,): sum_j discount^j r_{k+j} to the end of the row's episode in the rows;
      complete (N,) bool: that episode truly terminated inside the rows, so G is its whole
      return (a time limit, whose next row starts a new episode without a terminal, or an
      episode still open at the last row, leaves G short); episode_end (N,) bool: the row
      is its episode's last in the rows; continuity: the share of a lane's consecutive
      rows that join, s' of one being s of the next: were the layout wrong, almost none
      would).
    """
    n = len(reward)
    if n % lanes:
        raise ValueError(f"{n} replay rows are not a whole number of iterations of {lanes} "
                         "lanes")
    it = n // lanes
    shape = (it, lanes)
    obs_, nxt = obs.reshape(it, lanes, -1), next_obs.reshape(it, lanes, -1)
    r, term = reward.reshape(shape), terminal.reshape(shape) > 0
    joins = np.all(nxt[:-1] == obs_[1:], axis=-1)  # (it - 1, lanes)
    end = term.copy()
    end[:-1] |= ~joins
    g = np.zeros(shape, np.float64)
    complete = np.zeros(shape, bool)
    for i in range(it - 1, -1, -1):
        last = i == it - 1
        after = np.zeros(lanes) if last else np.where(end[i], 0.0, g[i + 1])
        g[i] = r[i] + discount * after
        complete[i] = term[i] if last else term[i] | (~end[i] & complete[i + 1])
    continuity = float(joins.mean()) if joins.size else 1.0
    return g.reshape(n), complete.reshape(n), end.reshape(n), continuity


def _ranks(x) -> np.ndarray:
    """Ranks 0..n-1 of ``x``, tied values sharing their mean rank (the sparse rewards make
    many returns equal)."""
    _, inverse, counts = np.unique(np.asarray(x), return_inverse=True, return_counts=True)
    mean_rank = np.cumsum(counts) - (counts + 1) / 2.0
    return mean_rank[inverse.reshape(-1)]


def spearman(x, y) -> float:
    """Spearman's rank correlation of x and y; nan where either is constant (or n < 2)."""
    x, y = np.asarray(x), np.asarray(y)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(_ranks(x), _ranks(y))[0, 1])


def within_state_spearman(q, g) -> dict:
    """Spearman(q[n], g[n]) across the K latents of each state n (q, g: (N, K)), over the
    states where neither is constant: ``mean``, ``median``, ``states`` (how many count) and
    ``per_state`` (N,) (nan where left out)."""
    per = np.array([spearman(a, b) for a, b in zip(np.asarray(q), np.asarray(g))])
    ok = np.isfinite(per)
    return dict(mean=float(per[ok].mean()) if ok.any() else float("nan"),
                median=float(np.median(per[ok])) if ok.any() else float("nan"),
                states=int(ok.sum()), per_state=per)


def rollout_reliability(g) -> dict:
    """How well M-rollout mean returns can rank latents at one state at all.

    Args:
      g: (N, K, M) realized returns of M independent rollouts of each of K latents at N
        states (M >= 2).
    Returns ``split_half``: per state, Spearman across the K latents between the means of
    the first M // 2 and of the other rollouts, averaged over the states where neither is
    constant (``states`` of them); and ``reliability``: Spearman-Brown's 2r / (1 + r) of
    it, the reliability of the mean of all M (an approximation for rank correlations).
    A critic that knew every E[G | s, u_i] would reach a within-state Spearman of about
    sqrt(reliability) against the M-rollout means. With M = 1, nan.
    """
    g = np.asarray(g, np.float64)
    half = g.shape[-1] // 2
    if half == 0:
        return dict(split_half=float("nan"), reliability=float("nan"), states=0)
    w = within_state_spearman(g[..., :half].mean(-1), g[..., half:].mean(-1))
    r = w["mean"]
    return dict(split_half=r, reliability=2 * r / (1 + r) if np.isfinite(r) and r > -1
                else float("nan"), states=w["states"])


def run_rows(state, run: int):
    """Run ``run``'s written replay rows as host arrays, oldest first (a buffer that
    wrapped, with ``OnlineConfig.replay_capacity`` under the run's transitions, starts
    at its next insert)."""
    rep = state.replay
    size, insert = int(np.asarray(rep.size)[run]), int(np.asarray(rep.insert)[run])
    capacity = jax.tree.leaves(rep.data)[0].shape[1]  # (runs, C, ...) leaves
    start = insert if size == capacity else 0
    return {f.name: np.roll(np.asarray(getattr(rep.data, f.name)[run, :size]), -start,
                            axis=0)
            for f in dataclasses.fields(rep.data)}


def make_values(trainer, samples: int):
    """A jitted ``values(critic, actor, frozen, obs (N, S), privileged (N, P), u (N, U),
    key) -> (Q (N,), V (N,))``: min over the twin critics of Q(s, s+, u), and its mean over
    ``samples`` actions of the policy ``actor`` (one run's)."""
    sac, sample = trainer.sac, trainer.agent.sample

    @jax.jit
    def values(critic, actor, frozen, obs, priv, u, key):
        q = jnp.min(sac.q_values(critic, obs, priv, u), axis=0)
        v = jnp.mean(jax.vmap(lambda k: jnp.min(sac.q_values(
            critic, obs, priv, sample(actor, frozen, obs, k)[0]), axis=0))(
            jax.random.split(key, samples)), axis=0)
        return q, v

    return values


def replay_check(trainer, state, run: int, values, key) -> dict:
    """Measure 2 of the module doc for run ``run`` of the loaded (stacked) state."""
    rows = run_rows(state, run)
    g, complete, end, cont = episode_returns(rows["obs"], rows["next_obs"], rows["reward"],
                                             rows["terminal"], trainer.config.num_envs,
                                             trainer.config.sac.discount)
    pick = lambda tree: jax.tree.map(lambda x: x[run], tree)  # noqa: E731
    q, v = values(pick(state.sac.critic), pick(state.sac.actor), pick(state.frozen),
                  jnp.asarray(rows["obs"]), jnp.asarray(rows["privileged"]),
                  jnp.asarray(rows["action"]), key)
    q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
    m = complete
    return dict(rows=int(len(g)), complete_rows=int(m.sum()),
                episodes=int((end & m).sum()), continuity=cont,
                mean_g=float(g[m].mean()) if m.any() else float("nan"),
                mean_q=float(q[m].mean()) if m.any() else float("nan"),
                replay_adv=spearman(q[m] - v[m], g[m] - v[m]),
                replay_q=spearman(q[m], g[m]))


def branch_latents(trainer, state, k: int, key):
    """(lane (E * k,) int32, u0 (E * k, U)) of one run's (unstacked) state: at each training
    env's state, the policy's mode, k // 2 - 1 of its samples and k - k // 2 samples of the
    policy before the warm-up (snapshot slot P)."""
    E, agent = trainer.config.num_envs, trainer.agent
    obs = state.lanes.state.obs[:E]
    start = jax.tree.map(lambda x: x[-1], state.snapshots)
    n_pi = k // 2 - 1
    keys = jax.random.split(key, k)
    us = [agent.mode(state.sac.actor, state.frozen, obs)]
    us += [agent.sample(state.sac.actor, state.frozen, obs, kk)[0] for kk in keys[:n_pi]]
    us += [agent.sample(start, state.frozen, obs, kk)[0] for kk in keys[n_pi:k - 1]]
    u0 = jnp.stack(us, axis=1)  # (E, k, U)
    lane = jnp.repeat(jnp.arange(E, dtype=jnp.int32), k)
    return lane, u0.reshape(E * k, -1)


def make_branches(trainer, k: int, decisions: int, rollouts: int = 1):
    """A jitted ``branches(state, key) -> dict of (E, k, rollouts) arrays``: the trainer's
    ``branch_returns`` of one run's (unstacked) state from :func:`branch_latents`' latents,
    each rolled out ``rollouts`` times (every branch draws its own later decisions and
    decoder noise; compiled once for every run)."""

    @jax.jit
    def branches(one, key):
        k_lat, k_run = jax.random.split(key)
        lane, u0 = branch_latents(trainer, one, k, k_lat)
        lane, u0 = jnp.repeat(lane, rollouts), jnp.repeat(u0, rollouts, axis=0)
        out = trainer.branch_returns(one, lane, u0, k_run, decisions)
        return jax.tree.map(lambda v: v.reshape(-1, k, rollouts), out)

    return branches


def branch_check(branches, state, run: int, key) -> dict:
    """Measure 1 of the module doc for run ``run`` of the loaded (stacked) state."""
    out = branches(jax.tree.map(lambda x: x[run], state), key)
    out = {name: np.asarray(v, np.float64) for name, v in out.items()}
    k, m = out["q"].shape[1:]
    reliability = rollout_reliability(out["g"])
    q = out["q"][..., 0]  # the same latent in every rollout
    out = {name: v.mean(-1) for name, v in out.items()}
    w_g = within_state_spearman(q, out["g"])
    w_soft = within_state_spearman(q, out["g_soft"])
    return dict(branches=int(out["q"].size * m), latents_per_state=k, rollouts=m,
                g_split_half=reliability["split_half"],
                g_reliability=reliability["reliability"],
                within_g=w_g["mean"], within_g_states=w_g["states"],
                within_soft=w_soft["mean"], within_soft_states=w_soft["states"],
                branch_terminated=float(out["terminated"].mean()),
                branch_decisions=float(out["decisions"].mean()),
                mean_branch_g=float(out["g"].mean()), mean_branch_q=float(out["q"].mean()),
                g_spread=float(np.mean(np.ptp(out["g"], axis=1))))


def load_run(argv: list[str]):
    """(trainer, state, record, args) of the run that ``argv`` (the run's own ``online``
    arguments and this script's) names: a finished run is loaded from a temporary copy of
    its folder; an unfinished one trains in ``--out`` first. The run is built and driven by
    ``train.table2.run_method`` (``duskill-mjx online``'s), whose call of
    ``run_online`` is wrapped here to keep the trainer and the final state."""
    import train.table2 as t2
    from train.cli_online import add_online_parsers, check_run, table2_config
    from train.table2_config import level_targets

    p = argparse.ArgumentParser(prog="critic_check.py", add_help=False)
    sub = p.add_subparsers(dest="command")
    add_online_parsers(sub)
    o = sub.choices["online"]
    o.prog = "critic_check.py"
    o.add_argument("--check-out", required=True, help="folder for critic_check.json/.md")
    o.add_argument("--latents", type=int, default=8,
                   help="latents rolled out per saved state (default 8)")
    o.add_argument("--rollouts", type=int, default=4,
                   help="rollouts per latent, whose mean return ranks it, and whose halves "
                        "give the ranking's reliability (default 4; 1: no reliability)")
    o.add_argument("--decisions", type=int, default=0,
                   help="decisions per branch (default: the episode cap's, to the end)")
    o.add_argument("--value-samples", type=int, default=8,
                   help="policy samples per state for V(s) (default 8)")
    o.add_argument("--check-overwrite", action="store_true",
                   help="replace critic_check.json/.md in --check-out")
    args = p.parse_args(["online"] + argv)
    require_positive(o, args, "value_samples")
    require_positive(o, args, "rollouts")
    if args.latents < 4:
        o.error(f"--latents must be >= 4, got {args.latents}")
    refuse_overwrite(o, argparse.Namespace(overwrite=args.check_overwrite),
                     "critic_check.json", "critic_check.md", folder=args.check_out,
                     option="--check-out")
    name = args.method.lower()
    finished = os.path.isfile(os.path.join(args.out, "online", name, "result.json"))
    tmp = tempfile.mkdtemp(prefix="critic_check_") if finished else None
    kept = {}
    real = t2.run_online

    def keep(trainer, keys, runs, **kw):
        state, logs = real(trainer, keys, runs, **kw)
        kept.update(trainer=trainer, state=state)
        return state, logs

    try:
        if finished:
            shutil.copytree(args.out, tmp, dirs_exist_ok=True)
        run_args = argparse.Namespace(**{**vars(args), "out": tmp or args.out})
        cfg = table2_config(run_args, [name], [args.level],
                            targets=(args.target,) if args.target else None)
        if not args.target:
            cfg = dataclasses.replace(cfg, targets_per_level=1)
        level_targets(cfg)
        check_run(cfg)  # the datasets and schedule, refused in one line before any work
        with mock.patch.object(t2, "run_online", keep):
            record = t2.run_method(cfg, name, log=lambda m: print(m, flush=True))
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return kept["trainer"], kept["state"], record, args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    trainer, state, record, args = load_run(argv)
    decisions = args.decisions or -(-trainer.schedule.max_steps // trainer.agent.horizon)
    values = make_values(trainer, args.value_samples)
    branches = make_branches(trainer, args.latents, decisions, args.rollouts)
    runs = record["runs"]
    rows = []
    for r in range(len(runs)):
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), r)
        k_rep, k_branch = jax.random.split(key)
        row = dict(run=r, variant=runs[r].get("variant"), seed=runs[r]["seed"],
                   target=runs[r]["target"])
        row.update(branch_check(branches, state, r, k_branch))
        row.update(replay_check(trainer, state, r, values, k_rep))
        rows.append(row)
        print(f"run {r}: within-state Spearman(Q, G) {row['within_g']:.3f} (soft "
              f"{row['within_soft']:.3f}), replay Spearman(A, G - V) {row['replay_adv']:.3f}",
              flush=True)
    def mean(key):  # over the runs where it is defined (nan where none is)
        v = np.asarray([r[key] for r in rows], np.float64)
        return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")

    summary = dict(device=jax.devices()[0].device_kind, method=record.get("method"),
                   level=args.level, run_folder=os.path.abspath(args.out),
                   discount=trainer.config.sac.discount, latents=args.latents,
                   decisions=decisions, rollouts=args.rollouts,
                   value_samples=args.value_samples,
                   commit=record.get("commit"), source=record.get("source"), runs=rows,
                   mean_within_g=mean("within_g"), mean_within_soft=mean("within_soft"),
                   mean_g_reliability=mean("g_reliability"), mean_replay_adv=mean("replay_adv"))
    lines = [f"{summary['method']} {args.level}, {len(rows)} runs of {summary['run_folder']}, "
             f"card {summary['device']}; discount {summary['discount']}; {args.latents} "
             f"latents per saved state, each the mean of {args.rollouts} rollouts of up to "
             f"{decisions} decisions; V(s) from {args.value_samples} policy samples",
             "", "| run | variant | seed | within-state Spearman(Q, G) (states) | soft G | "
             "G reliability | G spread | branch Q | replay Spearman(A, G - V) (complete rows) "
             "| replay Spearman(Q, G) | replay mean Q | replay mean G |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['variant'] or ''} | {r['seed']} | "
                     f"{r['within_g']:.2f} ({r['within_g_states']}) | {r['within_soft']:.2f} | "
                     f"{r['g_reliability']:.2f} | {r['g_spread']:.3f} | {r['mean_branch_q']:.3f} | "
                     f"{r['replay_adv']:.2f} ({r['complete_rows']}) | {r['replay_q']:.2f} | "
                     f"{r['mean_q']:.2f} | {r['mean_g']:.2f} |")
    lines += ["", f"mean within-state Spearman(Q, G): {summary['mean_within_g']:.3f} (soft "
              f"{summary['mean_within_soft']:.3f}; the returns' reliability "
              f"{summary['mean_g_reliability']:.3f}, an exact critic's about its square root); "
              f"mean replay Spearman(A, G - V): {summary['mean_replay_adv']:.3f}"]
    publish(args.check_out, "critic_check", summary, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
