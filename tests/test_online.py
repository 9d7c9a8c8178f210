"""The online trainer (duskill_mjx/online.py) and its host driver (train/online.py):
collection, replay, SAC updates, the warm-up, evaluations, checkpoints and resume.

The trainer runs on pure-JAX toy tasks (not MJX) so that learning fits a CPU test: a
point mass (obs = [position, goal] in 2-D, the action moves the point by 0.2 * a, reward =
-|position - goal| per step, 20-step episodes, time limit only) and a goal bandit whose
best latent is known (:class:`GoalBandit`).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from program_consts import largest_inner_constant
from test_sac import toy_skill_model  # tests/test_sac.py

import train.online
from duskill_mjx.agent import last_layer, make_skill_agent
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, stack_datasets
from duskill_mjx.fewshot import FewShotConfig, make_fewshot_fit
from duskill_mjx.method import Method
from duskill_mjx.methods import make_method, method_names
from duskill_mjx.methods.bc import BCConfig, make_bc_method
from duskill_mjx.online import make_train
from duskill_mjx.online_config import OnlineConfig, schedule
from duskill_mjx.online_state import RunInputs
from duskill_mjx.sac import SACConfig, sac_hyper
from train.online import chunk_program_ahead, compiled_programs, run_online


class PointEnv:
    """Pure-JAX 2-D point reaching a random goal (brax-style API of MultiStageEnv)."""

    observation_size = 4
    action_size = 2
    episode_length = 20
    privileged_size = 1

    def privileged_state(self, state):  # the time step, which the observation lacks
        return state.pipeline_state[2].astype(jnp.float32)[None] / self.episode_length

    def reset_with_params(self, key, params):
        pos, goal = jnp.split(jax.random.uniform(key, (4,), minval=-1.0, maxval=1.0), 2)
        # the empty array stands for MJX Data's zero-size fields, which orbax cannot save
        return State(pipeline_state=(pos, goal, jnp.int32(0), jnp.zeros((0, 3))),
                     obs=jnp.concatenate([pos, goal]),
                     reward=jnp.float32(0), done=jnp.float32(0),
                     metrics={"stages_completed": jnp.float32(0), "stages_reached": jnp.float32(0),
                              "reward_dense": jnp.float32(0)},
                     info={"truncation": jnp.float32(0)})

    def step(self, state, action):
        pos, goal, t, empty = state.pipeline_state
        pos = jnp.clip(pos + 0.2 * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
        dist = jnp.linalg.norm(pos - goal)
        t = t + 1
        done = (t >= self.episode_length).astype(jnp.float32)  # the time limit alone
        return state.replace(pipeline_state=(pos, goal, t, empty), obs=jnp.concatenate([pos, goal]),
                             reward=-dist, done=done, info={"truncation": done},
                             # all of its reward is shaping (reward_dense, MultiStageEnv's
                             # name for that part of a reward)
                             metrics={"stages_completed": (dist < 0.1).astype(jnp.float32),
                                      "stages_reached": (dist < 0.1).astype(jnp.float32),
                                      "reward_dense": -dist})


ENV_PARAMS = jnp.zeros(())  # the point task has no per-lane parameters


def _runs(params, n=1):
    stack = lambda x: jnp.stack([jnp.asarray(x)] * n)
    return RunInputs(params=jax.tree.map(stack, params), env_params=stack(ENV_PARAMS),
                     demo_index=jnp.zeros((n,), jnp.int32))


# ---- replay buffer -------------------------------------------------------------------------


BC_TOY = BCConfig(obs_size=4, action_size=2, hidden=64, depth=2)


def test_an_env_without_the_online_metrics_is_refused_by_name():
    """make_train's env contract: an env whose metrics lack one it reads fails at the init's
    trace (before any compile or online work) with a ValueError naming it."""

    class NoReached(PointEnv):
        def reset_with_params(self, key, params):
            s = super().reset_with_params(key, params)
            return s.replace(metrics={k: v for k, v in s.metrics.items()
                                      if k != "stages_reached"})

    method = make_bc_method(BC_TOY)
    cfg = OnlineConfig(total_env_steps=16, num_envs=2, chunk_env_steps=8,
                       updates_per_iteration=1, eval_envs=1, warmup_steps=0,
                       sac=SACConfig(hidden=8, depth=1, batch_size=4))
    trainer = make_train(cfg, NoReached(), method, method.online_agent())
    params = method.init(jax.random.PRNGKey(0))
    run = jax.tree.map(lambda x: x[0], _runs(params))
    with pytest.raises(ValueError, match="metrics lack stages_reached; it has reward_dense, "
                                         "stages_completed"):
        jax.eval_shape(trainer.init, jax.random.PRNGKey(1), run, None)


def test_action_level_sac_learns_point_task():
    """1,600 env steps (200 iterations of 8 envs, 800 updates) from an untrained actor."""
    env = PointEnv()
    method = make_bc_method(BC_TOY)
    cfg = OnlineConfig(total_env_steps=1600, num_envs=8, chunk_env_steps=800,
                       updates_per_iteration=4, eval_envs=16, warmup_steps=0,
                       sac=SACConfig(hidden=64, depth=2, batch_size=64, lr=1e-3))
    agent = method.online_agent()
    trainer = make_train(cfg, env, method, agent)
    params = method.init(jax.random.PRNGKey(0))  # an untrained BC net starts the actor
    _, logs = run_online(trainer, jax.random.split(jax.random.PRNGKey(1), 1), _runs(params),
                         log=lambda m: None)
    assert [int(r["env_steps"][0]) for r in logs] == [0, 800, 1600]
    # 16 evaluation episodes per chunk edge, all in the last call: each ran from its reset
    # to the time limit
    assert all(r["eval_length"][0] == env.episode_length for r in logs)
    # reference: uniform random actions on the same task
    keys = jax.random.split(jax.random.PRNGKey(2), 256)

    def random_episode(k):
        s = env.reset_with_params(k, ENV_PARAMS)

        def step(c, kk):
            s, ret = c
            s = env.step(s, jax.random.uniform(kk, (2,), minval=-1, maxval=1))
            return (s, ret + s.reward), None

        return jax.lax.scan(step, (s, 0.0), jax.random.split(k, env.episode_length))[0][1]

    random_return = float(jnp.mean(jax.vmap(random_episode)(keys)))
    first, last = logs[0]["eval_return"][0], logs[-1]["eval_return"][0]
    # the optimum is about -2.5 (a few steps to the goal, then ~0); random is about -16
    assert last > 0.5 * random_return, (random_return, first, last)
    assert last > first + 3.0
    assert logs[-1]["updates"][0] > 0 and np.isfinite(logs[-1]["critic_loss"][0])


TINY_SKILL = DuSkillConfig(hidden=16, depth=1, horizon=2, latent_rho=2, latent_sigma=2,
                           diffusion_steps=3, obs_size=4, action_size=2, batch_size=8)
SKILL_ONLINE = OnlineConfig(total_env_steps=48, num_envs=2, chunk_env_steps=16,
                            updates_per_iteration=2, eval_envs=2, max_steps=10, warmup_steps=3,
                            sac=SACConfig(hidden=16, depth=1, batch_size=8))


def _toy_demos(t=12):
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (1, t + 1, 4)).astype(np.float32)
    act = np.tanh(rng.normal(size=(1, t, 2))).astype(np.float32)
    ds = DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                       valid=jnp.ones((1, t), bool), omega=jnp.full((1, t), 4.0),
                       subtask=jnp.zeros((1, t), jnp.int32), stage=jnp.zeros((1, t), jnp.int32),
                       lengths=jnp.full((1,), t, jnp.int32))
    return stack_datasets([ds], TINY_SKILL.horizon)


@pytest.fixture(scope="module")
def skill_setup():
    method = make_method("duskill", TINY_SKILL)
    agent = method.online_agent()
    # windows of 3 rows: every test of it runs the n-step sampling (n_step 1 by default,
    # the one-step target)
    trainer = make_train(SKILL_ONLINE, PointEnv(), method, agent, _toy_demos(), n_window=3)
    params = jax.jit(method.init)(jax.random.PRNGKey(0))  # one compile, not op by op
    return trainer, params


def test_warmup_demos_are_an_argument_not_baked_in(skill_setup):
    _, params = skill_setup
    method = make_method("duskill", TINY_SKILL)
    demos = _toy_demos(t=500)  # larger than any other constant of the program
    trainer = make_train(SKILL_ONLINE, PointEnv(), method, method.online_agent(), demos)
    init, _ = compiled_programs(trainer)  # traced only, not compiled
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    assert largest_inner_constant(init, keys, _runs(params, 2)) < demos.data.observations.size


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(state)]


def test_skill_level_resume_equals_uninterrupted(skill_setup, tmp_path, monkeypatch):
    trainer, params = skill_setup
    keys = jax.random.split(jax.random.PRNGKey(5), 2)  # two runs side by side
    runs = _runs(params, 2)
    full_msgs = []
    full, logs = run_online(trainer, keys, runs, log=full_msgs.append, groups=[("run 1", [1])])
    assert len(logs) == 4 and [int(r["env_steps"][0]) for r in logs] == [0, 16, 32, 48]
    # the warm-up's and each chunk's line again for the group's runs alone (run 1's own)
    lines = [m for m in full_msgs if m.startswith("chunk") and " run 1: " in m]
    assert len(lines) == 3
    c0, c1 = logs[1]["cost"]
    assert f"{c0:.3g}" != f"{c1:.3g}"  # (so the line tells the runs apart)
    assert f"cost {c1:.3g} [{c1:.3g}, {c1:.3g}]" in lines[0], lines[0]
    assert any(m.startswith("warm-up run 1: ") and "warmup_shift" in m for m in full_msgs)
    assert np.asarray(full.replay.size).tolist() == [24, 24]  # 3 chunks x 4 iters x 2 envs
    # train_reward: each chunk's mean reward over its 8 transitions (the replay's rows, in
    # insertion order: nothing has wrapped)
    rewards = np.asarray(full.replay.data.reward).reshape(2, 3, 8)
    np.testing.assert_allclose([r["train_reward"] for r in logs[1:]],
                               rewards.mean(-1).T, rtol=1e-5, atol=1e-7)
    assert np.any(rewards != 0)
    # (so the evaluation phase inserted nothing); its episodes ran to max_steps = 10
    assert all(r["eval_length"] == [10.0, 10.0] for r in logs)
    assert int(np.asarray(full.sac.steps)[0]) > 0
    # the two runs differ (their own keys), and the skill model was never trained
    assert not np.allclose(np.asarray(full.sac.critic["Dense_0"]["kernel"])[0],
                           np.asarray(full.sac.critic["Dense_0"]["kernel"])[1])
    for a, b in zip(jax.tree.leaves(full.frozen.params), jax.tree.leaves(runs.params)):
        np.testing.assert_array_equal(a, b)
    # the run's latent bound is in the record (the warm-up metrics), per run and dimension
    halfwidth = np.asarray(logs[0]["warmup"]["latent_halfwidth"])
    assert halfwidth.shape == (2, 4) and np.all(halfwidth > 0)
    np.testing.assert_allclose(halfwidth, np.asarray(full.frozen.bound.halfwidth), rtol=1e-6)
    # every time-limit end bootstraps (the point env has no true end): no terminal row
    assert not np.any(np.asarray(full.replay.data.terminal))

    ckpt = str(tmp_path / "ckpt")
    part, _ = run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=lambda m: None,
                         stop_after_chunks=1)  # "killed" after chunk 1
    assert int(np.asarray(part.iteration)[0]) == 4
    msgs = []
    resumed, rlogs = run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=msgs.append)
    assert any("resumed after chunk 1" in m for m in msgs)
    walls = [r["wall_s"] for r in rlogs]  # the resumed run's clock goes on from chunk 1's
    assert walls == sorted(walls) and walls[0] > 0
    # the whole run's time, both calls, to the end of the last call's evaluation
    assert rlogs[0]["run_wall_s"] > walls[-1] and logs[0]["run_wall_s"] > logs[-1]["wall_s"]
    for a, b in zip(_leaves(full), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    # placed as the fresh run's state (orbax restores committed arrays): the resumed calls
    # ran the chunk program already compiled (else two more compiles, one per placement mix)
    assert ([x.committed for x in jax.tree.leaves(resumed)]
            == [x.committed for x in jax.tree.leaves(full)])
    assert [r["eval_score"] for r in rlogs] == [r["eval_score"] for r in logs]
    # the point env reaches exactly what it completes (it has no constraint)
    assert [r["eval_reached"] for r in logs] == [r["eval_score"] for r in logs]
    assert logs[0]["start_reached"] == logs[0]["start_score"]
    # a finished checkpoint returns its logs without starting a compile
    def no_compile(*args):
        raise AssertionError("a finished run started compiling its chunk program")

    monkeypatch.setattr(train.online, "chunk_program_ahead", no_compile)
    _, again = run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=lambda m: None)
    assert [r["eval_score"] for r in again] == [r["eval_score"] for r in logs]
    assert again[0]["run_wall_s"] == rlogs[0]["run_wall_s"]  # the saved run's, not this call's
    monkeypatch.undo()
    # the warm-up moved the policy's choice off the prior's mean, and the record survives a
    # resume
    assert all(c > 0 and np.isfinite(c) for c in logs[0]["warmup"]["warmup_shift"])
    # snapshot 0's base is the warmed-up policy, slot P's the one before the warm-up: the
    # prior; the residual starts at zero offset in both (its last layer zero)
    start = make_method("duskill", TINY_SKILL).init_policy(params, None, None)
    mlp, last = last_layer(full.snapshots["offset"])
    for off in jax.tree.leaves(full.snapshots["offset"][mlp][last]):
        assert not np.any(np.asarray(off)[:, [0, -1]])
    moved = []
    for snap, s0 in zip(jax.tree.leaves(full.snapshots["base"]), jax.tree.leaves(start)):
        s0 = np.broadcast_to(np.asarray(s0), (2,) + s0.shape)  # both runs
        np.testing.assert_array_equal(np.asarray(snap)[:, -1], s0)
        moved.append(not np.allclose(np.asarray(snap)[:, 0], s0))
    assert any(moved)
    assert rlogs[0]["warmup"] == logs[0]["warmup"]
    # the start policy's evaluation is in every row, the same, and survives a resume
    assert all(r["start_return"] == logs[0]["start_return"] for r in logs + rlogs)
    assert logs[0]["start_length"] == [10.0, 10.0]
    with pytest.raises(ValueError, match="another run"):
        run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=lambda m: None,
                   identity={"method": "other"})


def test_the_warm_up_is_the_few_shot_fit_on_the_run_s_trajectory(skill_setup):
    """init's warm-up (snapshot 0) is make_fewshot_fit's fit of the start policy on the
    run's trajectory, with the first of the six keys init splits from the run's key and
    the method's few-shot learning rate and batch size; the log's warm-up losses are the
    fit's first and last."""
    trainer, params = skill_setup
    method = make_method("duskill", TINY_SKILL)
    key = jax.random.PRNGKey(5)
    init, _ = compiled_programs(trainer)
    state, warm = init(key[None], _runs(params))
    fit = make_fewshot_fit(method, _toy_demos(), FewShotConfig(
        steps=SKILL_ONLINE.warmup_steps, batch_size=TINY_SKILL.batch_size))
    start = method.init_policy(params, None, None)
    policy, trace = jax.jit(fit)(params, start, jnp.int32(0), jax.random.split(key, 6)[0])
    for a, b in zip(jax.tree.leaves(policy), jax.tree.leaves(state.snapshots["base"])):
        np.testing.assert_allclose(np.asarray(b)[0, 0], a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(warm["warmup_loss_first"], [trace["loss"][0]], rtol=1e-5)
    np.testing.assert_allclose(warm["warmup_loss_last"], [trace["loss"][-1]], rtol=1e-5)
    assert float(trace["loss"][-1]) != float(trace["loss"][0])


def _two_frozen_runs(skill_setup, name, values):
    """One training chunk of two runs from the same key and warm-up, their SAC setting
    ``name`` at each of ``values`` and the actor and temperature frozen (step sizes of 0 in
    their SACHyper; SACConfig refuses an actor step size of 0), so they differ only where
    that setting acts: (state, chunk metrics), every leaf (2, ...)."""
    trainer, params = skill_setup
    hypers = [sac_hyper(trainer.agent, dataclasses.replace(SKILL_ONLINE.sac, **{name: v}))
              .replace(actor_lr=jnp.float32(0.0), alpha_lr=jnp.float32(0.0)) for v in values]
    runs = _runs(params, 2).replace(hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    init, chunk = compiled_programs(trainer)
    state, _ = init(jnp.stack([jax.random.PRNGKey(5)] * 2), runs)
    return chunk(state, jnp.int32(trainer.schedule.iterations_per_chunk))


def test_dense_reward_weighs_the_shaping_part_of_the_replayed_reward(skill_setup):
    """Two runs from the same key and warm-up with the actor frozen (a step size of 0), so
    on the same trajectories: dense_reward 0.5 replays half of the point env's reward (all
    of it shaping, its reward_dense metric); the returns stay the env's."""
    state, m = _two_frozen_runs(skill_setup, "dense_reward", (1.0, 0.5))
    n = int(np.asarray(state.replay.size)[0])
    r = np.asarray(state.replay.data.reward)[:, :n]
    assert n > 0 and np.any(r[0] != 0)
    np.testing.assert_allclose(r[1], 0.5 * r[0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m["train_reward"])[1],
                               0.5 * np.asarray(m["train_reward"])[0], rtol=1e-6)
    ret = np.asarray(state.lanes.ret)
    np.testing.assert_array_equal(ret[0], ret[1])
    with pytest.raises(ValueError, match="SACConfig.dense_reward"):
        SACConfig(dense_reward=-1.0)


def test_offset_bound_keeps_the_sampled_latents_near_the_warm_up_s_choice(skill_setup):
    """Two runs on the same key and warm-up with the actor frozen, offset_bound 0 and 0.1:
    the run's frozen state carries its bound, and the second run's replayed latents lie
    within 0.1 of the prior's standard deviations of the warm-up's choice at their state in
    every dimension, where the first run's do not."""
    from duskill_mjx.agent import bound_offset
    from duskill_mjx.methods.duskill import make_duskill_skill_model

    trainer, params = skill_setup
    state, _ = _two_frozen_runs(skill_setup, "offset_bound", (0.0, 0.1))
    np.testing.assert_allclose(np.asarray(state.frozen.offset_bound), [0.0, 0.1])
    n = int(np.asarray(state.replay.size)[0])
    prior_moments = make_duskill_skill_model(TINY_SKILL).prior_moments
    far = []
    for r in (0, 1):
        run = jax.tree.map(lambda x: x[r], state)
        obs, z = run.replay.data.obs[:n], run.replay.data.action[:n]
        std = prior_moments(params, obs)[1]
        bound = run.frozen.bound
        unsquash = lambda v: bound.center + bound.halfwidth * jnp.arctanh(  # noqa: E731
            jnp.clip((v - bound.center) / bound.halfwidth, -1 + 1e-6, 1 - 1e-6))
        b = unsquash(trainer.agent.mode(run.sac.actor, run.frozen, obs))  # offset mean 0
        far.append(float(jnp.max(jnp.abs(unsquash(z) - b) / std)))
    assert far[1] <= 0.1 + 1e-3 < far[0]
    np.testing.assert_allclose(bound_offset(jnp.array([0.02, 50.0]), jnp.float32(0.1)),
                               [0.1 * np.tanh(0.2), 0.1], rtol=1e-6)
    np.testing.assert_array_equal(bound_offset(jnp.array([50.0]), jnp.float32(0.0)), [50.0])
    with pytest.raises(ValueError, match="SACConfig.offset_bound"):
        SACConfig(offset_bound=-1.0)


def test_n_step_changes_the_critic_targets_alone(skill_setup):
    """Two runs on the same trajectories (the actor frozen) with n_step 1 and 3: the same
    replay, other critic targets (three decisions' rewards before the bootstrap); a run's
    n_step beyond the trainer's windows is refused before any work."""
    state, m = _two_frozen_runs(skill_setup, "n_step", (1, 3))
    for x in jax.tree.leaves(state.replay.data):
        np.testing.assert_array_equal(np.asarray(x)[0], np.asarray(x)[1])
    tq = np.asarray(m["target_q"])
    assert np.isfinite(tq).all() and tq[0] != tq[1]
    trainer, params = skill_setup
    hyper = sac_hyper(trainer.agent, dataclasses.replace(SKILL_ONLINE.sac, n_step=4))
    runs = _runs(params, 1).replace(hyper=jax.tree.map(lambda x: x[None], hyper))
    with pytest.raises(ValueError, match="n_step 4 exceeds the trainer's n_window 3"):
        run_online(trainer, jax.random.PRNGKey(0)[None], runs)


def test_chunk_compiled_ahead_equals_the_jitted_chunk(skill_setup):
    """run_online's chunk program, compiled on a thread beside init for init's output
    shapes, gives what the jitted chunk gives from the same state, training and in the
    last (evaluation) call; it is built once per trainer and shapes (so that a resume in
    the same process reuses it)."""
    trainer, params = skill_setup
    keys = jax.random.split(jax.random.PRNGKey(5), 2)  # the resume test's runs: its program
    runs = _runs(params, 2)
    ready = chunk_program_ahead(trainer, keys, runs)
    init, chunk = compiled_programs(trainer)
    state, _ = init(keys, runs)
    for iters in (trainer.schedule.iterations_per_chunk, 0):
        twin = jax.tree.map(jnp.copy, state)  # both programs donate their state
        ahead, m_ahead = ready()(state, jnp.int32(iters))
        jitted, m_jitted = chunk(twin, jnp.int32(iters))
        for a, b in zip(_leaves((ahead, m_ahead)), _leaves((jitted, m_jitted))):
            np.testing.assert_array_equal(a, b)
        state = ahead
    assert chunk_program_ahead(trainer, keys, runs)() is ready()


@pytest.mark.parametrize("num_envs,eval_envs", [(2, 3), (8, 1)])
def test_last_call_evaluates_every_chunk_edge_policy(num_envs, eval_envs):
    """Each training call keeps the policy it starts from; the last call (0 iterations)
    evaluates snapshot j exactly as a standalone evaluation of the actor after j chunks
    with key eval_key (the action level: deterministic actions, so the episodes are
    equal), and group P = num_chunks + 1 the policy before the warm-up, every group from
    the same initial states, while the training envs stay as they were. Both sides of
    the stepped window's width W = max(E, G * Ev): 2 envs (W = 15 evaluation lanes) and 8
    (W = E: the last call's window holds 3 frozen training envs)."""
    env = PointEnv()
    method = make_bc_method(BC_TOY)
    E = num_envs
    cfg = OnlineConfig(total_env_steps=12 * E, num_envs=E, chunk_env_steps=4 * E,
                       updates_per_iteration=2, learning_starts=4, eval_envs=eval_envs,
                       max_steps=10,
                       warmup_steps=0, sac=SACConfig(hidden=16, depth=1, batch_size=8, lr=1e-2))
    trainer = make_train(cfg, env, method, method.online_agent())
    init, chunk = compiled_programs(trainer)
    params = method.init(jax.random.PRNGKey(0))
    state, _ = init(jax.random.split(jax.random.PRNGKey(7), 1), _runs(params))
    actors = []
    for _ in range(trainer.schedule.num_chunks):
        actors.append(jax.tree.map(lambda x: np.asarray(x[0]), state.sac.actor))
        state, m = chunk(state, jnp.int32(trainer.schedule.iterations_per_chunk))
        assert np.asarray(m["eval_score"]).shape == (1, 5) and not np.any(m["eval_length"])
    actors.append(jax.tree.map(lambda x: np.asarray(x[0]), state.sac.actor))
    lanes_before = jax.tree.map(np.asarray, state.lanes)
    state, m = chunk(state, jnp.int32(0))
    assert np.asarray(m["eval_env_steps"]).tolist() == [[0, 4 * E, 8 * E, 12 * E, 0]]
    assert np.asarray(m["updates"]).tolist() == [0.0]
    evaluate = jax.jit(trainer.evaluate)
    actors.append(method.init_policy(params, None, None))  # group P: the start policy
    for j, actor in enumerate(actors):
        score, ret, length = evaluate(actor, None, ENV_PARAMS, state.eval_key[0])
        np.testing.assert_allclose(np.asarray(m["eval_return"])[0, j], np.mean(ret), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(m["eval_length"])[0, j], np.mean(length))
        np.testing.assert_allclose(np.asarray(m["eval_score"])[0, j], np.mean(score))
    # training moved the actor, so the groups' policies differ
    assert not np.allclose(jax.tree.leaves(actors[0])[0], jax.tree.leaves(actors[-2])[0])
    # paired: with no warm-up, snapshot 0 is the start policy, so groups 0 and P play the
    # same policy from the same initial states: the same episodes
    for k in ("eval_return", "eval_length", "eval_score"):
        assert np.asarray(m[k])[0, 0] == np.asarray(m[k])[0, -1]
    assert np.asarray(m["eval_return"])[0, 0] != np.asarray(m["eval_return"])[0, -2]
    for a, b in zip(jax.tree.leaves(lanes_before), jax.tree.leaves(state.lanes)):
        np.testing.assert_array_equal(a[:, :E], np.asarray(b)[:, :E])  # training lanes kept


def test_bad_configs_raise():
    class NoPrivileged:
        observation_size, action_size, episode_length = 4, 2, 20

    method = make_bc_method(BC_TOY)
    with pytest.raises(ValueError, match="no privileged_state"):
        make_train(OnlineConfig(warmup_steps=0), NoPrivileged(), method, method.online_agent())

    class NoTruncation(PointEnv):
        def reset_with_params(self, key, params):
            return super().reset_with_params(key, params).replace(info={})

    cfg = OnlineConfig(total_env_steps=16, num_envs=2, chunk_env_steps=8,
                       updates_per_iteration=1, eval_envs=1, warmup_steps=0,
                       sac=SACConfig(hidden=8, depth=1, batch_size=4))
    trainer = make_train(cfg, NoTruncation(), method, method.online_agent())
    run = jax.tree.map(lambda x: x[0], _runs(method.init(jax.random.PRNGKey(0))))
    with pytest.raises(ValueError, match="lacks 'truncation'"):
        jax.eval_shape(trainer.init, jax.random.PRNGKey(1), run, None)
    with pytest.raises(ValueError, match="num_envs"):
        OnlineConfig(num_envs=0)
    with pytest.raises(ValueError, match="divide"):
        OnlineConfig(total_env_steps=100, chunk_env_steps=30)
    with pytest.raises(ValueError, match="multiple of num_envs"):
        schedule(OnlineConfig(total_env_steps=60, chunk_env_steps=30, num_envs=4), 10, 3000)
    with pytest.raises(ValueError, match="demo"):
        method = make_bc_method(BC_TOY)
        make_train(OnlineConfig(warmup_steps=5), PointEnv(), method, method.online_agent())
    # the registry knows which methods train online, and at which level
    levels = {n: make_method(n).online_agent for n in method_names()}
    assert {n: a().name for n, a in levels.items() if a is not None} == {
        "bc": "action", "spirl-c": "skill", "duskill": "skill"}


# ---- a toy whose best latent is known ---------------------------------------------------------


class GoalBandit:
    """One skill decision per episode: obs = 2 g for a goal g drawn at reset, (0.5, -0.5) or
    (-0.5, 0.5); each of the H = 2 steps pays 1 - |a - g|^2 for the action a, and the
    episode then truly ends. With the toy skill model's decoder a = tanh(z), the best
    latent is z* = atanh(g) (return 2). Its privileged state is [g, t]."""

    observation_size = 2
    action_size = 2
    episode_length = 2
    privileged_size = 3

    def privileged_state(self, state):
        g, t = state.pipeline_state
        return jnp.concatenate([g, t.astype(jnp.float32)[None]])

    def reset_with_params(self, key, params):
        g = jnp.where(jax.random.bernoulli(key), 1.0, -1.0) * jnp.array([0.5, -0.5])
        zero = jnp.float32(0)
        return State(pipeline_state=(g, jnp.int32(0)), obs=2.0 * g, reward=zero, done=zero,
                     metrics={"stages_completed": zero, "stages_reached": zero,
                              "reward_dense": zero},
                     info={"truncation": zero})

    def step(self, state, action):
        g, t = state.pipeline_state
        t = t + 1
        r = 1.0 - jnp.sum((action - g) ** 2)
        return state.replace(pipeline_state=(g, t), reward=r,
                             done=(t >= self.episode_length).astype(jnp.float32),
                             metrics={**state.metrics, "reward_dense": r})


def test_skill_level_sac_finds_the_best_latent_and_the_critics_rank_latents():
    """Skill-level SAC at the paper's settings (log alpha from 0, the clamp, 0.5 nats of
    target KL per dimension, the bounded latent), the residual actor on the prior, on the
    goal bandit:
    the deterministic policy's latent decodes to within 0.1 of each goal (it starts about
    0.5 away) and its evaluation return rises to near the best, 2. Then the trainer's
    branches from the final state (the critics' diagnostic): each latent's realized return
    is the bandit's closed form, q is the critics' value, and the critics rank latents at
    one state as their returns do."""
    env = GoalBandit()
    model, init = toy_skill_model(obs_size=2, latent=2, horizon=2)
    method = Method(name="toy", config=None, horizon=2, init=init, pretrain_loss=None,
                    init_policy=lambda params, demos=None, source=None: model.init_policy(params),
                    fewshot_loss=None, init_carry=None, act=None)
    agent = make_skill_agent(model, hidden=32, depth=2)
    cfg = OnlineConfig(total_env_steps=2400, num_envs=8, chunk_env_steps=800,
                       updates_per_iteration=8, eval_envs=8, warmup_steps=0,
                       sac=SACConfig(hidden=32, depth=2, batch_size=64, lr=1e-3))
    trainer = make_train(cfg, env, method, agent)
    params = init(jax.random.PRNGKey(0))
    state, logs = run_online(trainer, jax.random.split(jax.random.PRNGKey(1), 1),
                             _runs(params), log=lambda m: None)
    one = jax.tree.map(lambda x: x[0], state)
    # the critics read [obs, privileged, latent]; the actor's offset net reads obs
    assert one.sac.critic["Dense_0"]["kernel"].shape[-2] == 2 + 3 + 2
    goals = jnp.array([[0.5, -0.5], [-0.5, 0.5]])
    start_actor = jax.tree.map(lambda x: x[-1], one.snapshots)  # before any training
    start = jnp.tanh(agent.mode(start_actor, one.frozen, 2.0 * goals))
    final = jnp.tanh(agent.mode(one.sac.actor, one.frozen, 2.0 * goals))
    assert float(jnp.max(jnp.abs(start - goals))) > 0.3, start
    assert float(jnp.max(jnp.abs(final - goals))) < 0.1, final
    first, last = logs[0]["eval_return"][0], logs[-1]["eval_return"][0]
    assert last > 1.8 and last > first + 0.3, (first, last)
    assert logs[-1]["clamped"][0] == 0.0 and np.isfinite(logs[-1]["critic_loss"][0])

    # branches: every training env's state, 16 latents spread over the bound
    E, K = cfg.num_envs, 16
    lane = jnp.repeat(jnp.arange(E, dtype=jnp.int32), K)
    u0 = jax.random.uniform(jax.random.PRNGKey(3), (E * K, 2), minval=one.frozen.bound.low,
                            maxval=one.frozen.bound.high)
    out = jax.jit(trainer.branch_returns, static_argnums=4)(one, lane, u0,
                                                           jax.random.PRNGKey(4), 3)
    g = one.lanes.state.pipeline_state[0][:E][lane]
    want = 2.0 * (1.0 - jnp.sum((jnp.tanh(u0) - g) ** 2, axis=-1))
    np.testing.assert_allclose(out["g"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["g_soft"], out["g"])  # no decision after the first
    assert bool(jnp.all(out["terminated"])) and np.all(np.asarray(out["decisions"]) == 1)
    priv = jax.vmap(env.privileged_state)(jax.tree.map(lambda x: x[lane], one.lanes.state))
    q = jnp.min(trainer.sac.q_values(one.sac.critic, one.lanes.state.obs[lane], priv, u0), 0)
    np.testing.assert_allclose(out["q"], q, rtol=1e-5, atol=1e-5)
    import critic_check  # benchmarks/critic_check.py (on the path: test_sac.py puts it there)

    within = critic_check.within_state_spearman(np.asarray(out["q"]).reshape(E, K),
                                                np.asarray(out["g"]).reshape(E, K))
    assert within["states"] == E and within["mean"] > 0.8, within
    # the script's own branches: 8 latents per state, 2 rollouts each; the bandit ends
    # after one decision, so the rollouts agree (reliability 1) and Q ranks the latents
    row = critic_check.branch_check(critic_check.make_branches(trainer, 8, 3, rollouts=2),
                                    state, 0, jax.random.PRNGKey(5))
    assert (row["rollouts"], row["branches"], row["g_reliability"]) == (2, E * 8 * 2, 1.0)
    assert row["within_g_states"] > 0 and row["within_g"] > 0.5, row
