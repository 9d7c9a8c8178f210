"""Do an online run's critics rank its replayed actions as their realized returns do?

AWAC's actor update (the ``awac`` SAC preset) moves the policy towards the replayed
actions u_D in proportion to exp(A / beta), with A = Q(s, u_D) - V(s) from the critics.
If the critics rank the replayed actions wrongly, the update selects the wrong ones, and
the policy cannot rise however long it trains (issue 5; the README's "V(s) from eight
samples, and a 10x reward, at the preset"). This script reloads a finished online run
and compares, per run, the critics' values of its replay buffer's rows with the
discounted return each row actually led to in its episode.

  duskill-mjx online --data D --out /tmp/sw --sac-preset awac --seeds 3      # the run
  python benchmarks/critic_check.py --data D --out /tmp/sw --sac-preset awac --seeds 3 \\
      --check-out /tmp/cc                                        # the same arguments

It takes the run's own ``online`` arguments (it builds the run as ``duskill-mjx online``
does), copies the run folder to a temporary one and loads its final checkpoint there, so
the run's own records are left as they are. A run that has not finished (no
``result.json``) is refused.

Per run, over the rows whose episode ended inside the buffer:
- ``G``: the realized discounted return from the row, sum_j discount^j r_{k+j} to the
  episode's end (a time-limit end cuts it off; the critics bootstrap past it, so rows
  near such an end have a lower G than their Q should be);
- ``Q``: min over the twin critics of Q(s, u_D), and ``A`` = Q - V(s), with V(s) the mean
  of that min over ``--value-samples`` actions of the final policy;
- ``spearman_q``: the rank correlation of Q with G; ``spearman_a`` that of A with G;
- ``awac_gain``: over random batches of the update's size, the mean of G weighted as
  AWAC weights the rows (B softmax(A / beta) over the batch, beta the run's) minus the
  batch's plain mean of G: positive where the update's weights pick rows that led to
  more return, with its standard error over the batches.

Episodes are found from the rows themselves: the training lanes insert one row each per
iteration, so lane e's row of iteration i is row i * E + e, and an episode ends after
the row whose ``next_obs`` is not the lane's next row's ``obs`` (a reset came between).
``continuity`` is the share of a lane's consecutive rows that join: were that layout
wrong, almost none would, and every episode would be one row long. The rows were collected by every policy the run had, so
their returns are those policies', and the final critics' Q is for the final policy; at
the ``awac`` preset the policy moves little (see the run's ``final - 0``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from report import publish, refuse_overwrite, require_positive  # benchmarks/report.py


def episode_returns(obs, next_obs, reward, terminal, lanes: int, discount: float):
    """Realized discounted returns of replay rows laid out iteration-major.

    Args:
      obs, next_obs: (N, S) rows' states; reward, terminal: (N,); N a multiple of
        ``lanes``, row i * lanes + e being lane e's row of iteration i.
    Returns:
      (G (N,), complete (N,) bool: the row's episode ended inside the rows, episode_end
      (N,) bool: the row is its episode's last, continuity: the share of a lane's
      consecutive rows that join).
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
    end = np.zeros(shape, bool)
    end[:-1] = ~joins | term[:-1]
    end[-1] = term[-1]  # else the lane's last episode is still open
    g = np.zeros(shape, np.float64)
    complete = np.zeros(shape, bool)
    for i in range(it - 1, -1, -1):
        after = np.zeros(lanes) if i == it - 1 else np.where(end[i], 0.0, g[i + 1])
        g[i] = r[i] + discount * after
        # the episode ends here, or goes on into the lane's next row, whose own does
        complete[i] = end[i] if i == it - 1 else end[i] | complete[i + 1]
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


def awac_gain(g, a, beta: float, batch: int, batches: int, rng) -> tuple[float, float]:
    """Mean over ``batches`` random batches (rows drawn with replacement, as the replay
    samples) of sum(w G) / B - mean(G), w = B softmax(A / beta); and its standard error
    (``batches`` >= 2)."""
    if beta <= 0 or len(g) == 0:
        return float("nan"), float("nan")
    idx = rng.integers(0, len(g), (batches, batch))
    ab, gb = a[idx] / beta, g[idx]
    w = np.exp(ab - ab.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    d = (w * gb).sum(axis=1) - gb.mean(axis=1)
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(batches))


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
    """A jitted ``values(critic, actor, frozen, obs (N, S), u (N, U), key) -> (Q (N,),
    V (N,))``: min over the twin critics of Q(s, u), and its mean over ``samples`` actions
    of the policy ``actor`` (one run's params; compiled once for every run)."""
    import envs
    from duskill_mjx.sac import make_sac

    sac = make_sac(trainer.agent, envs.OBS_SIZE, trainer.config.sac)
    sample = trainer.agent.sample

    @jax.jit
    def values(critic, actor, frozen, obs, u, key):
        q = jnp.min(sac.q_values(critic, obs, u), axis=0)
        v = jnp.mean(jax.vmap(lambda k: jnp.min(sac.q_values(
            critic, obs, sample(actor, frozen, obs, k)[0]), axis=0))(
            jax.random.split(key, samples)), axis=0)
        return q, v

    return values


def check(trainer, state, record: dict, samples: int, batches: int, seed: int) -> list:
    """One dict of the module doc's measures per run of the loaded state."""
    discount = trainer.config.sac.discount
    lanes = trainer.config.num_envs
    batch = trainer.config.sac.batch_size
    beta = np.asarray(state.sac.hyper.awac_beta)
    runs = record["runs"]  # run_method's run_info, one per run of the state
    rng = np.random.default_rng(seed)
    values = make_values(trainer, samples)
    out = []
    for r in range(len(beta)):
        rows = run_rows(state, r)
        g, complete, end, cont = episode_returns(rows["obs"], rows["next_obs"],
                                                 rows["reward"], rows["terminal"], lanes,
                                                 discount)
        pick = lambda tree: jax.tree.map(lambda x: x[r], tree)  # noqa: E731
        q, v = values(pick(state.sac.critic), pick(state.sac.actor), pick(state.params),
                      jnp.asarray(rows["obs"]), jnp.asarray(rows["action"]),
                      jax.random.PRNGKey(seed + r))
        q, v = np.asarray(q, np.float64), np.asarray(v, np.float64)
        a = q - v
        m = complete
        gain, gain_se = awac_gain(g[m], a[m], float(beta[r]), batch, batches, rng)
        info = runs[r]
        out.append(dict(run=r, variant=info.get("variant"), seed=info["seed"],
                        target=info["target"],
                        rows=int(len(g)), complete_rows=int(m.sum()),
                        episodes=int((end & m).sum()), continuity=cont,
                        mean_g=float(g[m].mean()) if m.any() else float("nan"),
                        mean_q=float(q[m].mean()) if m.any() else float("nan"),
                        spearman_q=spearman(q[m], g[m]), spearman_a=spearman(a[m], g[m]),
                        awac_beta=float(beta[r]), awac_gain=gain, awac_gain_se=gain_se))
    return out


def load_finished(argv: list[str]):
    """(trainer, state, record, args) of the finished run that ``argv`` (the run's own
    ``online`` arguments) names, loaded from a temporary copy of its folder.

    It runs ``train.table2.train_method`` (``duskill-mjx online``'s ``run_method``, which
    also returns the trainer and the state): the pretraining and the online run resume
    from their finished checkpoints, so nothing trains."""
    import train.table2 as t2

    p = argparse.ArgumentParser(prog="critic_check.py", add_help=False)
    sub = p.add_subparsers(dest="command")
    t2.add_online_parsers(sub)
    o = sub.choices["online"]
    o.prog = "critic_check.py"
    o.add_argument("--check-out", required=True, help="folder for critic_check.json/.md")
    o.add_argument("--value-samples", type=int, default=8,
                   help="policy samples per state for V(s) (default 8)")
    o.add_argument("--batches", type=int, default=2000,
                   help="random batches for awac_gain (default 2000)")
    o.add_argument("--overwrite", action="store_true",
                   help="replace critic_check.json/.md in --check-out")
    args = p.parse_args(["online"] + argv)
    require_positive(o, args, "value_samples")
    if args.batches < 2:  # a standard error needs two
        o.error(f"--batches must be >= 2, got {args.batches}")
    refuse_overwrite(o, args, "critic_check.json", "critic_check.md", folder=args.check_out,
                     option="--check-out")
    name = args.method.lower()
    result = os.path.join(args.out, "online", name, "result.json")
    if not os.path.isfile(result):
        o.error(f"{result} does not exist: run `duskill-mjx online` with these arguments to "
                "its end first")
    tmp = tempfile.mkdtemp(prefix="critic_check_")
    try:
        shutil.copytree(args.out, tmp, dirs_exist_ok=True)
        run_args = argparse.Namespace(**{**vars(args), "out": tmp})
        cfg = t2._table2_config(run_args, [name], [args.level],
                                targets=(args.target,) if args.target else None)
        if not args.target:
            cfg = dataclasses.replace(cfg, targets_per_level=1)
        record, trainer, state = t2.train_method(cfg, name, log=lambda m: print(m, flush=True))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return trainer, state, record, args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    trainer, state, record, args = load_finished(argv)
    rows = check(trainer, state, record, args.value_samples, args.batches, args.seed)
    summary = dict(device=jax.devices()[0].device_kind, method=record.get("method"),
                   level=args.level, run_folder=os.path.abspath(args.out),
                   discount=trainer.config.sac.discount, value_samples=args.value_samples,
                   batches=args.batches, commit=record.get("commit"),
                   source=record.get("source"), runs=rows)
    lines = [f"{summary['method']} {args.level}, {len(rows)} runs of {summary['run_folder']}, "
             f"card {summary['device']}; discount {summary['discount']}, V(s) from "
             f"{args.value_samples} policy samples, awac_gain over {args.batches} batches",
             "", "| run | variant | seed | complete rows (episodes) | continuity | mean G | "
             "mean Q | spearman(Q, G) | spearman(A, G) | awac_gain (se) |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['variant'] or ''} | {r['seed']} | "
                     f"{r['complete_rows']} ({r['episodes']}) | {r['continuity']:.3f} | "
                     f"{r['mean_g']:.3f} | {r['mean_q']:.3f} | {r['spearman_q']:.2f} | "
                     f"{r['spearman_a']:.2f} | {r['awac_gain']:+.3f} "
                     f"({r['awac_gain_se']:.3f}) |")
    publish(args.check_out, "critic_check", summary, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
