"""Online RL inside jit (the paper's "Downstream Policy Learning" with SAC): the on-device
trainer of one run.

``make_train(config, env, method, agent, demos)`` returns an :class:`OnlineTrainer` of pure
functions for one run (PureJaxRL style): ``init(key, run, demos)`` warms the policy up on
one target trajectory of ``demos`` (an argument, not a closure: a captured stack would be
baked into the program as constants) and builds the whole training state (SAC learner,
on-device replay buffer, the run's batched envs, PRNG key, counters, the frozen
pretrained model); ``run_chunk(state, iters)`` keeps the policy it starts from and does
``iters`` iterations of collection + gradient updates without leaving the device, and
with ``iters`` 0 (a run's last call) evaluates every policy it kept; ``train(key, run,
demos)`` is the whole run. Runs are independent, so any number of them (seeds x settings
x targets of Table 2) run side by side under ``vmap`` in one program
(:func:`train.online.run_online`, the host driver: vmapped on a GPU, split over the local
GPUs when there are several; one at a time on a CPU).

One *iteration*: every one of the ``num_envs`` training envs makes one decision of the
agent (a skill latent every h = 10 env steps for DuSkill; an action every env step for
BC+SAC), the h env steps run with the decoder making every action from the current state,
each env's transition (s, s+, u, sum of the h rewards, terminal, s', s'+) goes into the
replay buffer, finished episodes are recorded and reset, and ``updates_per_iteration`` SAC
updates follow. s+ is the env's privileged state (``env.privileged_state``), which the
critics read beside the observation and the actor does not (asymmetric actor-critic:
observation and privileged state together are Markov for the reward). Episodes end when
the env says so (all four stages over, or its 3000-step limit) or at ``max_steps``; a
transition is terminal only where the env's ``done`` came without its
``info['truncation']`` (a true end: the four stages over, or a non-finite physics
state), so the env's time limit and the trainer's ``max_steps`` are bootstrapped
through. The schedule's counts are :mod:`duskill_mjx.online_config`'s.

The skill level's latent bound is fixed per run at init from the pretrained prior at the
states of the run's warm-up trajectory (the training envs' first states without one;
:mod:`duskill_mjx.agent`), and recorded among the warm-up metrics.

Evaluation: the learning curve is the deterministic policy's evaluation at every chunk
edge against env steps (the paper's sample-efficiency figure), and Table 2 is the last
one. Each training call keeps the policy it starts from (``OnlineState.snapshots``), and
a last call evaluates all seven at once in 7 x ``eval_envs`` lanes beside the (then
frozen) training envs, with the policy before the warm-up (the priors, or BC's
pretrained policy) in ``eval_envs`` more, every
policy from the same ``eval_envs`` initial states (reset keys of the run's ``eval_key``:
a paired curve): a run is 6 x 1,000 + one evaluation length (at most 3,000) sequential
env steps. An evaluation beside each chunk's training would make each chunk as long as
the longer of the two (3,000 steps for a policy that runs its episodes to their budgets),
and one after it would add the evaluation's length to every chunk.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from duskill_base.lanes import map_local, select_lanes
from duskill_mjx import replay as replay_lib
from duskill_mjx.agent import Agent
from duskill_mjx.data import DatasetStack
from duskill_mjx.fewshot import make_fewshot_fit
from duskill_mjx.method import Method
from duskill_mjx.online_config import OnlineConfig, schedule, warmup_config
from duskill_mjx.online_state import (
    EPISODE_KEYS,
    EVAL_KEYS,
    EVAL_OUTPUTS,
    START_KEYS,
    Lanes,
    OnlineState,
    OnlineTrainer,
    RunInputs,
    chunk_rows,
)
from duskill_mjx.sac import (
    Transition,
    clamp_divergence,
    make_sac,
    nstep_transitions,
    sac_hyper,
)


def make_train(config: OnlineConfig, env, method: Method, agent: Agent,
               demos: Optional[DatasetStack] = None, *,
               n_window: Optional[int] = None) -> OnlineTrainer:
    """Online SAC of ``agent`` for ``method`` in ``env`` (see the module docstring).

    Args:
      config: the schedule and SAC settings.
      env: a brax-style env with ``reset_with_params(key, env_params)``, ``step(state,
        action)``, ``observation_size``, ``episode_length``, ``privileged_size`` and
        ``privileged_state(state)`` (one lane's State -> (privileged_size,), for the
        critics), ``info["truncation"]`` (1 where ``done`` came from a time limit alone),
        ``metrics["stages_completed"]``, the score read at each episode's end,
        ``metrics["reward_dense"]``, the shaping part of each step's reward, which the
        runs' ``dense_reward`` weighs, and ``metrics["stages_reached"]``, the stages
        whose goal was reached in or out of their constraint (envs.MultiStageEnv, or a
        toy env in tests); an env without the privileged state is refused here, and one
        whose metrics or info lack one of them fails the init's trace with a ValueError
        naming it.
      method: the Method whose ``init_policy`` / ``fewshot_loss`` give the policy and its
        warm-up; ``agent.actor`` makes SAC's actor of that policy.
      agent: the method's ``online_agent()`` (or a ``duskill_mjx.agent.make_*_agent``).
      demos: DatasetStack (horizon ``method.horizon``) of the warm-up trajectories; needed
        when ``config.warmup_steps`` > 0.
      n_window: the most decisions a critic target may sum (the replay's windows: runs
        whose ``RunInputs.hyper.n_step`` differ share it; None: ``config.sac.n_step``).

    Returns an OnlineTrainer of pure functions (S = obs size, U = agent action size):
      init(key, run: RunInputs, demos) -> (OnlineState, warm-up metrics dict:
        warmup_loss_first / _last, the warm-up's few-shot loss, and ``agent.bind``'s and
        ``agent.actor``'s metrics: at the skill level the run's latent bound,
        latent_center and latent_halfwidth (U,), and warmup_shift); ``demos``: the
        trainer's ``demos()`` (or a stack of the same shapes).
      run_chunk(state, iters () int32) -> (state, metrics dict): keeps the policy the state
        holds as the next snapshot, then ``iters`` iterations; with ``iters`` 0 (the last
        call) it instead evaluates every snapshot taken and the start policy (before the
        warm-up), ``eval_envs`` episodes each, all at once (one lanes program: num_envs +
        G * eval_envs lanes, G = P + 1, P = num_chunks + 1).
        Metrics, scalars: env_steps (after the iterations), train_episodes / train_score
        / train_return (episodes that ended in the chunk), train_reward (the replayed reward
        per training transition, one decision, in the chunk: the env's, its shaping part
        weighted by the run's dense_reward; it needs no episode to end),
        updates, and the means of the SAC update metrics; (G,), zeros but in the last
        call: eval_env_steps (each snapshot's env steps), eval_score (mean stages_completed
        at episode end), eval_return, eval_length, eval_all (fraction of episodes with
        score 4), eval_reached (mean stages_reached at episode end). A run is
        ``num_chunks`` calls with the chunk's iterations and a last call with 0;
        :func:`chunk_rows` makes the log rows of them.
      run_chunks(states, iters) -> (states, metrics): run_chunk of R runs stacked on a
        leading axis (metrics leaves (R,) and (R, G)); the program
        :func:`train.online.compiled_programs` jits.
      train(key, run, demos) -> (state, curve): init, ``num_chunks`` chunks and the final
        evaluation; curve leaves are (num_chunks + 1,), row i the policy after i chunks.
      evaluate(actor, frozen, env_params, key) -> (score (Ev,), return (Ev,), length (Ev,)):
        one actor's evaluation alone (``frozen``: a run's ``OnlineState.frozen``; the last
        call resets every group as this does with key ``state.eval_key``: the same initial
        states for every policy).
      branch_returns(state, lane (N,) int32, u0 (N, U), key, decisions: static int) -> dict
        of (N,) arrays, for one run's state (no run axis): branch n copies training env
        ``lane[n]``'s current state, makes the decision u0[n] there, then follows the run's
        actor (its samples) for at most ``decisions`` decisions in all or to its episode's
        end. ``q``: min_i Q_i(s, s+, u0) of the critics; ``g``: the realized discounted
        return sum_j gamma^j r_j of the transition rewards as the run replays them;
        ``g_soft``: g - sum_{j >= 1} gamma^j alpha cc(s_j), the soft return the critics are
        trained towards; ``terminated`` (bool): the episode truly ended within the branch;
        ``decisions`` (float): the decisions it made. The critics' diagnostic
        (benchmarks/critic_check.py) ranks Q against these across latents at one state.
      sac: the SAC core (``q_values`` for diagnostics).

    Raises:
      ValueError: warm-up without demos, a demo stack of another horizon, or an agent whose
        horizon the schedule cannot fit (see :func:`duskill_mjx.online_config.schedule`).
    """
    sched = schedule(config, agent.horizon, env.episode_length)
    if config.warmup_steps > 0 and demos is None:
        raise ValueError("make_train: warmup_steps > 0 needs a demo DatasetStack")
    if demos is not None and demos.horizon != method.horizon:
        raise ValueError(f"make_train: demo stack horizon {demos.horizon} != method horizon "
                         f"{method.horizon}")
    if not (hasattr(env, "privileged_state") and hasattr(env, "privileged_size")):
        raise ValueError(f"make_train: the env {type(env).__name__} has no privileged_state / "
                         "privileged_size (the critics read them beside the observation)")
    Pv = int(env.privileged_size)
    sac = make_sac(agent, env.observation_size, config.sac, privileged_size=Pv)
    default_hyper = sac_hyper(agent, config.sac)  # the runs' settings without RunInputs.hyper
    E, Ev, h = config.num_envs, config.eval_envs, agent.horizon
    S, U = env.observation_size, agent.action_size
    max_steps = sched.max_steps
    warm_config = warmup_config(config, method)
    B = config.sac.batch_size
    NW = config.sac.n_step if n_window is None else n_window
    if not isinstance(NW, int) or NW < 1:
        raise ValueError(f"make_train: n_window must be an int >= 1, got {NW!r}")
    metric = "stages_completed"  # the score read at each episode's end

    def reset_lanes(keys, env_params) -> Lanes:
        states = map_local(lambda k: env.reset_with_params(k, env_params), (keys,))
        # the env contract's metrics and info, named at trace time (the init traces this
        # first)
        missing = [k for k in (metric, "reward_dense", "stages_reached")
                   if k not in states.metrics]
        if missing:
            raise ValueError(f"make_train: the env's metrics lack {', '.join(missing)}; it "
                             f"has {', '.join(sorted(states.metrics)) or 'none'} (online "
                             f"training reads {metric}, reward_dense and stages_reached)")
        if "truncation" not in states.info:
            raise ValueError("make_train: the env's State.info lacks 'truncation' (online "
                             "training bootstraps through an end with truncation 1)")
        n = keys.shape[0]
        return Lanes(states, jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.float32))

    def step_lanes(states, actions):
        return map_local(env.step, (states, actions))

    def privileged(states):
        """(n, Pv) the lanes' privileged states."""
        return jax.vmap(env.privileged_state)(states)

    def finished(lanes: Lanes) -> jax.Array:
        """(n,) bool: the lane's episode is over (done, or at the step cap)."""
        return (lanes.state.done > 0) | (lanes.t >= max_steps)

    def run_decision(u, frozen, lanes: Lanes, key, held=None):
        """The h env steps of one decision ``u`` (n, U) per lane, decoded with the agent's
        ``frozen``; lanes already over (or ``held`` (n,) bool) stay as they are.
        Returns (lanes, reward (n,) summed, over (n,), terminal (n,), dense (n,): the
        shaping part of that reward, the env's metric ``reward_dense``, summed)."""
        over0 = finished(lanes) if held is None else finished(lanes) | held
        u = jax.lax.stop_gradient(u)

        def one(carry, xs):
            state, t, total, dense, over = carry
            k, kk = xs
            a = agent.low_level(frozen, state.obs, u, k, kk)
            nxt = step_lanes(state, a)
            state = select_lanes(over, state, nxt)
            total = total + jnp.where(over, 0.0, nxt.reward)
            dense = dense + jnp.where(over, 0.0, nxt.metrics["reward_dense"])
            t = t + (~over).astype(jnp.int32)
            over = over | (nxt.done > 0) | (t >= max_steps)
            return (state, t, total, dense, over), None

        zero = jnp.zeros_like(lanes.ret)
        carry = (lanes.state, lanes.t, zero, zero, over0)
        (state, t, total, dense, over), _ = jax.lax.scan(
            one, carry, (jnp.arange(h, dtype=jnp.int32), jax.random.split(key, h)))
        # a true end: done without the env's truncation (a time limit); a cut at max_steps
        # has no done
        terminal = (state.done > 0) & ~(state.info["truncation"] > 0)
        return Lanes(state, t, lanes.ret + total), total, over, terminal, dense

    def warmup(policy, params, demo_index, key, demos):
        if warm_config is None:
            return policy, {"warmup_loss_first": jnp.float32(0), "warmup_loss_last": jnp.float32(0)}
        fit = make_fewshot_fit(method, demos, warm_config)
        policy, trace = fit(params, policy, demo_index, key)
        return policy, {"warmup_loss_first": trace["loss"][0],
                        "warmup_loss_last": trace["loss"][-1]}

    # The chunk program holds one batch of L = E + G * Ev lanes: the E training envs and G
    # groups of Ev evaluation lanes, group j for the policy after j chunks (j < P =
    # num_chunks + 1), group P for the policy before the warm-up. A training call keeps the
    # policy it starts from as its snapshot and trains; its evaluation lanes stay finished
    # (frozen). The last call (0 iterations) evaluates every group at once, so a run is
    # num_chunks x 1,000 training steps and one evaluation (up to 3,000 sequential env
    # steps) instead of one evaluation per chunk. One MJX step, reset and decoder serve
    # both (on a CPU one program for both compiles the DuSkill chunk program in 50.7 s
    # against 92.7 s for two).
    P = sched.num_chunks + 1
    G = P + 1
    L = E + G * Ev
    # The decision steps a window of W lanes, not all L: lanes [0, W) in training (the E
    # training envs and, for W > E, finished evaluation lanes) and [L - W, L) in the last
    # call (the evaluation lanes and, for W > G * Ev, frozen training envs). One MJX step
    # and decoder trace of width W serve both phases (a second trace would cost another
    # compile); the lanes outside the window are finished or frozen, so skipping them
    # changes no episode, and each decision simulates W instead of L lanes (80 of 130 at
    # the defaults: what many runs in one program pay for).
    W = max(E, G * Ev)

    def lane_reset_keys(k_reset, eval_key):
        """(L, 2): the training lanes' reset keys from ``k_reset``, then the evaluation
        lanes', the same Ev keys from ``eval_key`` for every group, as :func:`evaluate`
        with key ``eval_key`` would reset: every policy of a run is evaluated from the same
        Ev initial states (a paired curve: two policies' scores differ by the policies,
        not by their episodes' draws)."""
        evals = jax.random.split(jax.random.split(eval_key)[0], Ev)
        return jnp.concatenate([jax.random.split(k_reset, E), jnp.tile(evals, (G, 1))])

    def bound_states(run: RunInputs, demos: Optional[DatasetStack], lanes: Lanes):
        """(states (N, S), valid (N,)) the agent binds its latent bound at: the run's warm-up
        trajectory's states, or without demos the training envs' first states."""
        if demos is None:
            return lanes.state.obs[:E], jnp.ones((E,), bool)
        obs = demos.data.observations[run.demo_index]  # (N, T + 1, S)
        valid = demos.data.valid[run.demo_index]  # (N, T): the steps' states
        return obs[:, :-1].reshape(-1, S), valid.reshape(-1)

    def init(key, run: RunInputs, demos: Optional[DatasetStack]):
        k_warm, k_sac, k_reset, k_run, k_eval, k_actor = jax.random.split(key, 6)
        start = method.init_policy(run.params, None, None)
        hyper = default_hyper if run.hyper is None else run.hyper
        policy, warm_metrics = warmup(start, run.params, run.demo_index, k_warm, demos)
        example = Transition(obs=jnp.zeros((S,)), privileged=jnp.zeros((Pv,)),
                             action=jnp.zeros((U,)), reward=jnp.float32(0),
                             terminal=jnp.float32(0), next_obs=jnp.zeros((S,)),
                             next_privileged=jnp.zeros((Pv,)), last=jnp.float32(0),
                             discount=jnp.float32(0))
        lanes = reset_lanes(lane_reset_keys(k_reset, k_eval), run.env_params)
        # the evaluation lanes start finished: only the last call resets and runs them
        lanes = lanes.replace(t=jnp.where(jnp.arange(L) < E, lanes.t, max_steps))
        frozen, bind_metrics = agent.bind(run.params, *bound_states(run, demos, lanes),
                                          offset_bound=hyper.offset_bound)
        warm_metrics.update(bind_metrics)
        # SAC's actor from the warmed-up policy, and from the one before the warm-up (its
        # evaluation group), the parts new to both from the same key; the metrics at the
        # training envs' first states (the skill level's warmup_shift: how far the warm-up
        # moved the latent choice off the prior's mean)
        first = lanes.state.obs[:E]
        actor, actor_metrics = agent.actor(policy, frozen, first, k_actor)
        warm_metrics.update(actor_metrics)
        start = agent.actor(start, frozen, first, k_actor)[0]
        state = OnlineState(
            sac=sac.init(k_sac, actor, hyper),
            replay=replay_lib.init(sched.replay_capacity, example),
            lanes=lanes, key=k_run, iteration=jnp.int32(0), env_steps=jnp.int32(0),
            frozen=frozen, env_params=run.env_params,
            snapshots=jax.tree.map(
                lambda a, b: jnp.concatenate([jnp.broadcast_to(a, (P,) + a.shape), b[None]]),
                actor, start),
            snapshot_steps=jnp.zeros((G,), jnp.int32), calls=jnp.int32(0), eval_key=k_eval)
        return state, warm_metrics

    def collect(state: OnlineState, lanes: Lanes, training, start, final):
        """One decision of one run's L ``lanes``: the training lanes (stochastic, the current
        actor; frozen unless ``training``, a traced unbatched () bool) and the evaluation
        lanes (deterministic, group j the snapshot j), whose groups with a snapshot start
        from fresh resets on the last call's first decision (``start`` & ``final``)."""
        key, k_pi, k_dec, k_reset, k_upd = jax.random.split(state.key, 5)
        o = jnp.where(training, 0, L - W)  # the window (unbatched: one slice for all runs)
        window = lambda x: jax.lax.dynamic_slice_in_dim(x, o, W)  # noqa: E731

        def put(base, w):  # the window's lanes ``w`` into the L lanes ``base``
            return jax.tree.map(lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y, o, 0),
                                base, w)

        # one reset of the window's lanes (every lane's own key), for the finished training
        # lanes after the decision and the evaluation's start (a second reset in the
        # program makes the tiny chunk program's CPU compile 63 s instead of 45 s); the
        # flags are unbatched, so this is a real branch even under vmap
        fresh = jax.lax.cond(
            training | start,
            lambda: put(lanes, reset_lanes(window(lane_reset_keys(k_reset, state.eval_key)),
                                           state.env_params)),
            lambda: lanes)
        # groups with a snapshot (the start policy's always)
        taken = jnp.repeat((jnp.arange(G) < state.calls) | (jnp.arange(G) == P), Ev)
        begin = start & final & jnp.concatenate([jnp.zeros((E,), bool), taken])
        lanes = select_lanes(begin, fresh, lanes)
        obs = lanes.state.obs
        u_eval = jax.vmap(lambda pol, ob: agent.mode(pol, state.frozen, ob))(
            state.snapshots, obs[E:].reshape(G, Ev, S)).reshape(G * Ev, U)
        u_train = agent.sample(state.sac.actor, state.frozen, obs[:E], k_pi)[0]
        u = jnp.concatenate([u_train, u_eval])
        held = jnp.arange(L) < jnp.where(training, 0, E)
        moved, reward, over, terminal, dense = run_decision(
            window(u), state.frozen, jax.tree.map(window, lanes), k_dec, window(held))
        nxt = put(lanes, moved)
        # the run's transition reward: the shaping reward weighted by its dense_reward
        # (+ 0 at the default 1: the env's reward, bit for bit); returns stay the env's
        reward = reward + (state.sac.hyper.dense_reward - 1.0) * dense
        # the training lanes' transition (window [0, W) in training; unused in the last
        # call, whose window starts elsewhere)
        first = lambda tree: jax.tree.map(lambda x: x[:E], tree)  # noqa: E731
        step = (u[:E], obs[:E], privileged(first(lanes.state)), reward[:E], over[:E],
                terminal[:E], moved.state.obs[:E], privileged(first(moved.state)),
                moved.state.metrics[metric][:E].astype(jnp.float32), moved.ret[:E])
        return state.replace(key=key), nxt, fresh, (k_upd, step)

    def batch(replay, hyper, key) -> Transition:
        """A SAC batch of B rows, each of up to the run's n_step decisions of one env (the
        replay holds E rows per iteration, one per training env, in lane order)."""
        rows, valid = replay_lib.sample_windows(replay, key, B, NW, E)
        return nstep_transitions(rows, valid, hyper.n_step)

    def learn(state: OnlineState, lanes: Lanes, fresh: Lanes, k_upd, step):
        """One run's training after its decision: replay insert, resets of the training
        lanes that finished, SAC updates. Returns (state, lanes, metrics, ready, episodes)."""
        u, obs, priv, reward, over, terminal, next_obs, next_priv, score, ret = step
        replay = replay_lib.insert(state.replay, Transition(
            obs=obs, privileged=priv, action=u, reward=reward,
            terminal=terminal.astype(jnp.float32), next_obs=next_obs,
            next_privileged=next_priv, last=over.astype(jnp.float32),
            discount=jnp.full((E,), config.sac.discount, jnp.float32)))
        episodes = {"episodes": jnp.sum(over.astype(jnp.float32)),  # EPISODE_KEYS
                    "score": jnp.sum(jnp.where(over, score, 0.0)),
                    "return": jnp.sum(jnp.where(over, ret, 0.0)), "reward": jnp.sum(reward)}
        lanes = select_lanes(jnp.concatenate([over, jnp.zeros((G * Ev,), bool)]), fresh, lanes)

        def update(s, k):
            k_batch, k_sac = jax.random.split(k)
            return sac.update(s, state.frozen, batch(replay, s.hyper, k_batch), k_sac)

        learner, metrics = jax.lax.scan(update, state.sac,
                                        jax.random.split(k_upd, sched.updates_per_iteration))
        ready = replay.size >= sched.learning_starts
        learner = jax.tree.map(lambda a, b: jnp.where(ready, a, b), learner, state.sac)
        metrics = jax.tree.map(jnp.mean, metrics)
        new = state.replace(sac=learner, replay=replay, iteration=state.iteration + 1,
                            env_steps=state.env_steps + sched.env_steps_per_iteration)
        return new, lanes, metrics, ready, episodes

    def take_snapshot(state: OnlineState) -> OnlineState:
        """The policy a call starts from becomes snapshot ``calls`` (the last slot again
        past P calls), with its env steps."""
        j = jnp.minimum(state.calls, P - 1)
        return state.replace(
            snapshots=jax.tree.map(lambda s, a: s.at[j].set(a), state.snapshots,
                                   state.sac.actor),
            snapshot_steps=state.snapshot_steps.at[j].set(state.env_steps),
            calls=state.calls + 1)

    def run_chunks(states: OnlineState, iters):
        """``run_chunk`` of R runs at once (a leading run axis R on every leaf): the loop is
        outside the map over runs, so its phase (training, or the last call's evaluation)
        is one unbatched flag and the evaluation skips the SAC updates (a ``lax.cond``),
        and the loop ends when every run has done its iterations (and, in the last call,
        every evaluation episode)."""
        R = jax.tree.leaves(states)[0].shape[0]
        final = iters == 0
        states = map_local(take_snapshot, (states,))
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), states)

        def one_update(s):  # a SAC update's metrics, for their shapes
            k = jax.random.PRNGKey(0)
            return sac.update(s.sac, s.frozen, batch(s.replay, s.sac.hyper, k), k)[1]

        # the shapes of one update's metrics (traced without the env or the decoder: an
        # eval_shape of a whole decision would trace the MJX step a second time)
        update_shapes = jax.eval_shape(one_update, one)

        def zeros(tree):  # R runs' zeros of one run's shapes
            return jax.tree.map(lambda x: jnp.zeros((R,) + x.shape, x.dtype), tree)

        def no_episodes():
            return {k: jnp.zeros((R,), jnp.float32) for k in EPISODE_KEYS}

        acc0 = {"updates": zeros(update_shapes), "ready": jnp.zeros((R,), jnp.float32),
                "episodes": no_episodes()}

        def evaluating(lanes: Lanes) -> jax.Array:
            return jnp.any(~finished(lanes)[:, E:])

        def cond(carry):
            _, lanes, _, i = carry
            return (i < iters) | (final & (i == 0)) | evaluating(lanes)

        def body(carry):
            states, lanes, acc, i = carry
            training = i < iters
            states, lanes, fresh, (k_upd, step) = map_local(
                lambda s, ln: collect(s, ln, training, i == 0, final), (states, lanes))

            def train_branch(states, lanes):
                return map_local(learn, (states, lanes, fresh, k_upd, step))

            def eval_branch(states, lanes):
                return (states, lanes, zeros(update_shapes), jnp.zeros((R,), bool),
                        no_episodes())

            states, lanes, m, ready, eps = jax.lax.cond(training, train_branch, eval_branch,
                                                        states, lanes)
            r = ready.astype(jnp.float32)
            acc = {"updates": jax.tree.map(lambda a, x: a + r * x, acc["updates"], m),
                   "ready": acc["ready"] + r,
                   "episodes": jax.tree.map(jnp.add, acc["episodes"], eps)}
            return states, lanes, acc, i + 1

        states, lanes, acc, _ = jax.lax.while_loop(cond, body,
                                                   (states, states.lanes, acc0, jnp.int32(0)))
        states = states.replace(lanes=lanes)
        ev = lambda x: jnp.where(final, x, 0).reshape(R, G, Ev)  # noqa: E731
        score = ev(lanes.state.metrics[metric][:, E:].astype(jnp.float32))
        ret, length = ev(lanes.ret[:, E:]), ev(lanes.t[:, E:]).astype(jnp.float32)
        n_ep = acc["episodes"]["episodes"]
        ready = jnp.maximum(acc["ready"], 1.0)
        return states, {
            "eval_env_steps": jnp.where(final, states.snapshot_steps, 0),
            "eval_score": jnp.mean(score, -1), "eval_return": jnp.mean(ret, -1),
            "eval_length": jnp.mean(length, -1),
            "eval_all": jnp.mean((score >= 4).astype(jnp.float32), -1),
            "eval_reached": jnp.mean(ev(lanes.state.metrics["stages_reached"][:, E:]
                                        .astype(jnp.float32)), -1),
            "env_steps": states.env_steps, "train_episodes": n_ep,
            "train_score": acc["episodes"]["score"] / jnp.maximum(n_ep, 1.0),
            "train_return": acc["episodes"]["return"] / jnp.maximum(n_ep, 1.0),
            # a chunk's training transitions: E per iteration
            "train_reward": acc["episodes"]["reward"] / jnp.maximum(iters * E, 1),
            "updates": acc["ready"] * sched.updates_per_iteration,
            **{k: v / ready for k, v in acc["updates"].items()},
        }

    def evaluate(actor, frozen, env_params, key):
        """Standalone evaluation of one actor; the last chunk call resets every snapshot's
        lanes as this does with key ``state.eval_key``."""
        k_reset, k_run = jax.random.split(key)
        lanes = reset_lanes(jax.random.split(k_reset, Ev), env_params)

        def cond(carry):
            lanes = carry[0]
            return ~jnp.all(finished(lanes))

        def body(carry):
            lanes, k = carry
            k, k_step = jax.random.split(k)
            u = agent.mode(actor, frozen, lanes.state.obs)
            return run_decision(u, frozen, lanes, k_step)[0], k

        lanes, _ = jax.lax.while_loop(cond, body, (lanes, k_run))
        return lanes.state.metrics[metric].astype(jnp.float32), lanes.ret, lanes.t

    def branch_returns(state: OnlineState, lane, u0, key, decisions: int):
        """Branches from training envs' current states (make_train's docstring)."""
        lanes = jax.tree.map(lambda x: x[lane], state.lanes)
        learner, hp = state.sac, state.sac.hyper
        alpha = jnp.exp(learner.log_alpha)
        q = jnp.min(sac.q_values(learner.critic, lanes.state.obs, privileged(lanes.state), u0),
                    axis=0)
        zero = jnp.zeros_like(lanes.ret)

        def one(carry, xs):
            lanes, g, g_soft, ended, made = carry
            j, k = xs
            k_pi, k_dec = jax.random.split(k)
            u, c = agent.sample(learner.actor, state.frozen, lanes.state.obs, k_pi)
            u = jnp.where(j == 0, u0, u)
            alive = ~finished(lanes)
            lanes, reward, over, terminal, dense = run_decision(u, state.frozen, lanes, k_dec)
            reward = reward + (hp.dense_reward - 1.0) * dense
            disc = config.sac.discount ** j.astype(jnp.float32)
            g = g + jnp.where(alive, disc * reward, 0.0)
            penalty = jnp.where(alive & (j > 0),
                                disc * alpha * clamp_divergence(c, hp.max_divergence), 0.0)
            g_soft = g_soft + jnp.where(alive, disc * reward, 0.0) - penalty
            ended = ended | (alive & over & terminal)
            return (lanes, g, g_soft, ended, made + alive.astype(jnp.float32)), None

        carry = (lanes, zero, zero, jnp.zeros(lane.shape, bool), zero)
        (_, g, g_soft, ended, made), _ = jax.lax.scan(
            one, carry, (jnp.arange(decisions, dtype=jnp.int32),
                         jax.random.split(key, decisions)))
        return {"q": q, "g": g, "g_soft": g_soft, "terminated": ended, "decisions": made}

    def run_chunk(state: OnlineState, iters):
        state, metrics = run_chunks(jax.tree.map(lambda x: x[None], state), iters)
        return jax.tree.map(lambda x: x[0], (state, metrics))

    def train(key, run: RunInputs, demos: Optional[DatasetStack]):
        state, _ = init(key, run, demos)
        state, trains = jax.lax.scan(
            lambda s, _: run_chunk(s, jnp.int32(sched.iterations_per_chunk)), state, None,
            length=sched.num_chunks)
        state, last = run_chunk(state, jnp.int32(0))  # every snapshot's evaluation
        return state, chunk_rows(trains, last)

    return OnlineTrainer(config, sched, agent, sac, NW, init, run_chunk, run_chunks, train,
                         evaluate, branch_returns, lambda: demos)


__all__ = ["EVAL_KEYS", "EVAL_OUTPUTS", "Lanes", "OnlineState", "OnlineTrainer", "RunInputs",
           "START_KEYS", "chunk_rows", "make_train"]
