"""SAC (action and skill level), the on-device replay buffer and the online loop.

The online loop runs on a pure-JAX point-mass task (not MJX) so that learning fits a
CPU test: obs = [position, goal] in 2-D, the action moves the point by 0.2 * a, reward =
-|position - goal| per step, 20-step episodes (time limit only).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from duskill_mjx import replay
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.data import DeviceDataset, stack_datasets
from duskill_mjx.duskill import make_duskill
from duskill_mjx.methods.bc import BCConfig, make_bc_method
from duskill_mjx.nets import Gaussian, gaussian_log_prob
from duskill_mjx.sac import (
    SACConfig,
    make_duskill_skill_model,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
)
from train.online import (
    OnlineConfig,
    RunInputs,
    chunk_program_ahead,
    compiled_programs,
    make_train,
    online_agent,
    run_online,
    schedule,
)


class PointEnv:
    """Pure-JAX 2-D point reaching a random goal (brax-style API of MultiStageEnv)."""

    observation_size = 4
    action_size = 2
    episode_length = 20

    def reset_with_params(self, key, params):
        pos, goal = jnp.split(jax.random.uniform(key, (4,), minval=-1.0, maxval=1.0), 2)
        # the empty array stands for MJX Data's zero-size fields, which orbax cannot save
        return State(pipeline_state=(pos, goal, jnp.int32(0), jnp.zeros((0, 3))), obs=jnp.concatenate([pos, goal]),
                     reward=jnp.float32(0), done=jnp.float32(0),
                     metrics={"stages_completed": jnp.float32(0), "stages_reached": jnp.float32(0),
                              "reward_dense": jnp.float32(0)}, info={})

    def step(self, state, action):
        pos, goal, t, empty = state.pipeline_state
        pos = jnp.clip(pos + 0.2 * jnp.clip(action, -1.0, 1.0), -1.5, 1.5)
        dist = jnp.linalg.norm(pos - goal)
        t = t + 1
        return state.replace(pipeline_state=(pos, goal, t, empty), obs=jnp.concatenate([pos, goal]),
                             reward=-dist, done=(t >= self.episode_length).astype(jnp.float32),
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

def test_replay_inserts_wrap_and_sampling_sees_only_written_rows():
    buf = replay.init(5, {"x": jnp.zeros(()), "v": jnp.zeros((2,))})
    rows = lambda a: {"x": jnp.asarray(a, jnp.float32),
                      "v": jnp.stack([jnp.asarray(a, jnp.float32)] * 2, -1)}
    buf = replay.insert(buf, rows([1, 2, 3]))
    assert int(buf.size) == 3 and int(buf.insert) == 3
    got = replay.sample(buf, jax.random.PRNGKey(0), 500)
    assert set(np.asarray(got["x"]).tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(got["v"][:, 0], got["x"])  # rows stay together
    buf = replay.insert(buf, rows([4, 5, 6, 7]))  # wraps: 6 and 7 overwrite 1 and 2
    np.testing.assert_array_equal(buf.data["x"], [6, 7, 3, 4, 5])
    assert int(buf.size) == 5 and int(buf.insert) == 2
    got = set(np.asarray(replay.sample(buf, jax.random.PRNGKey(1), 500)["x"]).tolist())
    assert got == {3.0, 4.0, 5.0, 6.0, 7.0}
    with pytest.raises(ValueError, match="capacity 5"):
        replay.insert(buf, rows(np.arange(6)))
    with pytest.raises(ValueError, match="capacity"):
        replay.init(0, {"x": jnp.zeros(())})


# ---- distributions -------------------------------------------------------------------------

def test_tanh_gaussian_log_prob_matches_sampler():
    dist = Gaussian(jnp.array([[0.3, -1.0]]), jnp.array([[-0.5, 0.2]]))
    a, logp = tanh_gaussian_sample(dist, jax.random.PRNGKey(0))
    np.testing.assert_allclose(tanh_gaussian_log_prob(dist, a, clip=1 - 1e-7), logp, rtol=1e-4,
                               atol=1e-4)
    # it is a density on (-1, 1)^2: integrates to ~1 on a grid
    g = jnp.linspace(-0.9995, 0.9995, 801)
    aa = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    d1 = Gaussian(jnp.zeros((1, 2)), jnp.full((1, 2), -0.7))
    mass = jnp.sum(jnp.exp(tanh_gaussian_log_prob(d1, aa))) * (g[1] - g[0]) ** 2
    assert abs(float(mass) - 1.0) < 0.02


KL_CFG = DuSkillConfig(hidden=16, depth=2, horizon=2, latent_rho=3, latent_sigma=2,
                       diffusion_steps=3, obs_size=4, action_size=2)


def test_hierarchical_kl_to_prior_matches_monte_carlo():
    model = make_duskill(KL_CFG)
    skill = jax.jit(model.init)(jax.random.PRNGKey(0))
    sm = make_duskill_skill_model(KL_CFG, model)
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    # The policy starts as the prior: the KL is exactly 0.
    _, kl0 = sm.sample_policy(sm.init_policy(skill), skill, obs, jax.random.PRNGKey(2))
    np.testing.assert_allclose(kl0, 0.0, atol=1e-5)
    # A moved policy: the single-z_rho closed form, averaged, equals a Monte-Carlo
    # estimate of E_pi[log pi(z_rho, z_sigma | s) - log p(z_rho, z_sigma | s)].
    leaves, tree = jax.tree.flatten(sm.init_policy(skill))
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    policy = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape)
                                       for x, k in zip(leaves, keys)])
    rho, sig = model.modules["prior_rho"], model.modules["prior_sigma"]
    n = 20000
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    kl = jax.jit(jax.vmap(lambda k: sm.sample_policy(policy, skill, obs, k)[1]))(keys)  # (n, 3)

    def log_ratio(k):
        k1, k2 = jax.random.split(k)
        pr = rho.apply({"params": policy["pi_rho"]}, obs)
        zr = pr.mean + jnp.exp(pr.log_std) * jax.random.normal(k1, pr.mean.shape)
        ps = sig.apply({"params": policy["pi_sigma"]}, zr)
        zs = ps.mean + jnp.exp(ps.log_std) * jax.random.normal(k2, ps.mean.shape)
        qr = rho.apply({"params": skill["prior_rho"]}, obs)
        qs = sig.apply({"params": skill["prior_sigma"]}, zr)
        return (gaussian_log_prob(pr, zr) + gaussian_log_prob(ps, zs)
                - gaussian_log_prob(qr, zr) - gaussian_log_prob(qs, zs))

    mc = jax.jit(jax.vmap(log_ratio))(jax.random.split(jax.random.PRNGKey(4), n))
    closed, monte = np.asarray(kl.mean(0)), np.asarray(mc.mean(0))
    se = np.asarray(mc.std(0)) / np.sqrt(n)
    assert np.all(closed > 0.05)  # the test is not vacuous
    np.testing.assert_allclose(closed, monte, atol=float(4 * se.max() + 1e-3))
    # the second level matters: dropping it breaks the agreement
    kl_rho_only = _kl_rho(policy, skill, obs, rho)
    assert np.max(np.abs(np.asarray(kl_rho_only) - monte)) > 4 * se.max()


def test_policy_log_probs_match_the_closed_form_kl():
    """log_prob_policy (the advantage-weighted update's likelihood) is the density that
    sample_policy samples: E_pi[log pi(z | s) - log p(z | s)], both terms from
    log_prob_policy (p: the prior as a policy), equals the closed-form KL, for DuSkill's
    hierarchical policy and SPiRL-c's; the action level's log_prob is its sampler's."""
    from duskill_mjx.methods.spirl import SPiRLConfig, make_spirl, make_spirl_skill_model

    spirl_cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=4, action_size=2)
    cases = [(make_duskill_skill_model(KL_CFG), make_duskill(KL_CFG).init),
             (make_spirl_skill_model(spirl_cfg), make_spirl(spirl_cfg, closed_loop=True).init)]
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    n = 20000
    for sm, init in cases:
        skill = jax.jit(init)(jax.random.PRNGKey(0))
        prior = sm.init_policy(skill)
        leaves, tree = jax.tree.flatten(prior)
        keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
        policy = jax.tree.unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape)
                                           for x, k in zip(leaves, keys)])

        def one(k):
            z, kl = sm.sample_policy(policy, skill, obs, k)
            return kl, (sm.log_prob_policy(policy, skill, obs, z)
                        - sm.log_prob_policy(prior, skill, obs, z))

        kl, ratio = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), n))
        closed, monte = np.asarray(kl.mean(0)), np.asarray(ratio.mean(0))
        se = np.asarray(ratio.std(0)) / np.sqrt(n)
        assert np.all(closed > 0.05)  # not vacuous
        np.testing.assert_allclose(closed, monte, atol=float(4 * se.max() + 1e-3))
    agent, _ = _core(SACConfig())
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    a, logp = agent.sample(actor, None, obs, jax.random.PRNGKey(5))
    np.testing.assert_allclose(agent.log_prob(actor, None, obs, a), logp, rtol=1e-4, atol=1e-4)


def _kl_rho(policy, skill, obs, rho):
    from duskill_mjx.nets import kl_diag_gaussian

    a = rho.apply({"params": policy["pi_rho"]}, obs)
    b = rho.apply({"params": skill["prior_rho"]}, obs)
    return kl_diag_gaussian(a.mean, a.log_std, b.mean, b.log_std)


# ---- online loop ---------------------------------------------------------------------------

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
    trainer = make_train(cfg, NoReached(), method, online_agent("bc", method, cfg))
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
    agent = online_agent("bc", method, cfg)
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
    from duskill_mjx.methods import make_method

    method = make_method("duskill", TINY_SKILL)
    agent = online_agent("duskill", method, SKILL_ONLINE)
    trainer = make_train(SKILL_ONLINE, PointEnv(), method, agent, _toy_demos())
    params = jax.jit(method.init)(jax.random.PRNGKey(0))  # one compile, not op by op
    return trainer, params


def test_warmup_demos_are_an_argument_not_baked_in(skill_setup):
    from program_consts import largest_inner_constant

    from duskill_mjx.methods import make_method

    _, params = skill_setup
    method = make_method("duskill", TINY_SKILL)
    demos = _toy_demos(t=500)  # larger than any other constant of the program
    trainer = make_train(SKILL_ONLINE, PointEnv(), method,
                         online_agent("duskill", method, SKILL_ONLINE), demos)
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
    assert any(m.startswith("warm-up run 1: ") and "warmup_cost" in m for m in full_msgs)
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
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(runs.params)):
        np.testing.assert_array_equal(a, b)

    ckpt = str(tmp_path / "ckpt")
    part, _ = run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=lambda m: None,
                         stop_after_chunks=1)  # "killed" after chunk 1
    assert int(np.asarray(part.iteration)[0]) == 4
    # as if written before the SAC_ADDED fields existed: the saved config lacks them, and
    # the resume reads them at their historical values (upgraded_online), which are this
    # run's defaults
    import json
    import os

    from train.online import SAC_ADDED

    edited = 0
    for d, _, files in os.walk(ckpt):
        for f in files:
            try:
                with open(os.path.join(d, f)) as fh:
                    meta = json.load(fh)
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
            if isinstance(meta, dict) and "identity" in meta:
                sac = meta["identity"]["online"]["sac"]
                assert all(sac[k] == v for k, v in SAC_ADDED.items())
                for k in SAC_ADDED:
                    del sac[k]
                with open(os.path.join(d, f), "w") as fh:
                    json.dump(meta, fh)
                edited += 1
    assert edited == 1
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
    import train.online

    def no_compile(*args):
        raise AssertionError("a finished run started compiling its chunk program")

    monkeypatch.setattr(train.online, "chunk_program_ahead", no_compile)
    _, again = run_online(trainer, keys, runs, checkpoint_dir=ckpt, log=lambda m: None)
    assert [r["eval_score"] for r in again] == [r["eval_score"] for r in logs]
    assert again[0]["run_wall_s"] == rlogs[0]["run_wall_s"]  # the saved run's, not this call's
    monkeypatch.undo()
    # the warm-up moved the policy off the prior (KL > 0), and the record survives a resume
    assert all(c > 0 and np.isfinite(c) for c in logs[0]["warmup"]["warmup_cost"])
    # snapshot 0 is the warmed-up policy, slot P the one before the warm-up: the prior
    from duskill_mjx.methods import make_method

    start = make_method("duskill", TINY_SKILL).init_policy(params, None, None)
    moved = []
    for snap, s0 in zip(jax.tree.leaves(full.snapshots), jax.tree.leaves(start)):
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


def _two_frozen_runs(skill_setup, name, values):
    """One training chunk of two runs from the same key and warm-up, their SAC setting
    ``name`` at each of ``values`` and the actor frozen (actor_start past the chunk), so
    they differ only where that setting acts: (state, chunk metrics), every leaf (2, ...)."""
    from duskill_mjx.sac import sac_hyper

    trainer, params = skill_setup
    hypers = [sac_hyper(trainer.agent, dataclasses.replace(
        SKILL_ONLINE.sac, **{name: v}, actor_start=10 ** 6)) for v in values]
    runs = _runs(params, 2).replace(hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    init, chunk = compiled_programs(trainer)
    state, _ = init(jnp.stack([jax.random.PRNGKey(5)] * 2), runs)
    return chunk(state, jnp.int32(trainer.schedule.iterations_per_chunk))


def test_dense_reward_weighs_the_shaping_part_of_the_replayed_reward(skill_setup):
    """Two runs from the same key and warm-up with the actor frozen (actor_start past the
    chunk), so on the same trajectories: dense_reward 0.5 replays half of the point env's
    reward (all of it shaping, its reward_dense metric); the returns stay the env's."""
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


def test_explore_noise_moves_only_the_replayed_training_actions(skill_setup):
    """Two runs from the same key and warm-up with the actor frozen: explore_noise 0.5
    replays, at the first decision (the same states and policy samples in both runs), the
    noise-free run's latents plus noise of about that std. At noise 0 ``explore`` returns
    the actions as they are, and the action level's noisy actions stay in [-1, 1]."""
    from duskill_mjx.sac import explore

    state, _ = _two_frozen_runs(skill_setup, "explore_noise", (0.0, 0.5))
    data = state.replay.data
    e = SKILL_ONLINE.num_envs  # the first decision's rows
    np.testing.assert_array_equal(np.asarray(data.obs)[0, :e], np.asarray(data.obs)[1, :e])
    diff = (np.asarray(data.action)[1, :e] - np.asarray(data.action)[0, :e]).ravel()
    assert np.all(diff != 0) and 0.15 < np.std(diff) < 1.0, diff
    with pytest.raises(ValueError, match="SACConfig.explore_noise"):
        SACConfig(explore_noise=-0.1)
    bc = online_agent("bc", make_bc_method(BC_TOY), SKILL_ONLINE)
    u = jnp.array([[0.9, -0.2], [-1.0, 0.0]])
    np.testing.assert_array_equal(explore(bc, u, jnp.float32(0.0), jax.random.PRNGKey(0)), u)
    noisy = np.asarray(explore(bc, u, jnp.float32(5.0), jax.random.PRNGKey(0)))
    assert np.all(np.abs(noisy) <= 1.0) and np.any(np.abs(noisy) == 1.0)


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


def test_kl_to_warmup_anchors_the_regularizer_at_the_warmed_up_policy(skill_setup):
    """Two runs side by side, kl_to_warmup 0 and 1: run 1's frozen model holds the
    warmed-up policy in the priors' place (so its KL starts at 0) and the same decoder;
    run 0's is the pretrained model. The action level refuses the setting."""
    from duskill_mjx.sac import sac_hyper
    from train.online import ONLINE_LEVELS
    from train.table2 import Table2Config

    trainer, params = skill_setup
    agent = trainer.agent
    hypers = [sac_hyper(agent, dataclasses.replace(SKILL_ONLINE.sac, kl_to_warmup=v))
              for v in (0, 1)]
    runs = _runs(params, 2).replace(hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    init, _ = compiled_programs(trainer)
    state, warm = init(jnp.stack([jax.random.PRNGKey(5)] * 2), runs)  # the same warm-up
    run = lambda tree, r: jax.tree.map(lambda x: np.asarray(x)[r], tree)  # noqa: E731
    warmed = run(jax.tree.map(lambda x: x[:, 0], state.snapshots), 1)  # slot 0: warmed up
    p0, p1 = run(state.params, 0), run(state.params, 1)
    for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)
    for name, pol in (("prior_rho", "pi_rho"), ("prior_sigma", "pi_sigma")):
        for a, b in zip(jax.tree.leaves(p1[name]), jax.tree.leaves(warmed[pol])):
            np.testing.assert_array_equal(a, b)
    for name in params:
        if not name.startswith("prior"):  # the decoder (and encoders) untouched
            for a, b in zip(jax.tree.leaves(p1[name]), jax.tree.leaves(params[name])):
                np.testing.assert_array_equal(a, b)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 4))
    _, kl1 = agent.sample(warmed, p1, obs, jax.random.PRNGKey(2))
    _, kl0 = agent.sample(warmed, p0, obs, jax.random.PRNGKey(2))
    np.testing.assert_allclose(np.asarray(kl1), 0.0, atol=1e-5)
    assert float(jnp.min(kl0)) > 1e-4
    # the same warm-up, and warmup_cost is its distance from the priors in both
    for a, b in zip(jax.tree.leaves(warmed), jax.tree.leaves(run(state.snapshots, 0))):
        np.testing.assert_array_equal(a, np.asarray(b)[0])
    np.testing.assert_allclose(warm["warmup_cost"][0], warm["warmup_cost"][1], rtol=1e-6)
    method = make_bc_method(BC_TOY)
    bc = online_agent("bc", method)
    assert bc.name == ONLINE_LEVELS["bc"] and agent.name == ONLINE_LEVELS["duskill"]
    with pytest.raises(ValueError, match="kl_to_warmup=1 needs a skill-level agent"):
        sac_hyper(bc, SACConfig(kl_to_warmup=1))
    with pytest.raises(ValueError, match="SACConfig.kl_to_warmup"):
        SACConfig(kl_to_warmup=2)
    with pytest.raises(ValueError, match="run bc in a command of its own"):
        Table2Config(data="u", out="u", methods=("duskill", "bc"),
                     sweep=(("kl_to_warmup", (0, 1)),))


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
    trainer = make_train(cfg, env, method, online_agent("bc", method, cfg))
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


def test_skill_agent_shapes(skill_setup):
    trainer, params = skill_setup
    agent = trainer.agent
    assert agent.horizon == 2 and agent.action_size == 4
    policy = {"pi_rho": params["prior_rho"], "pi_sigma": params["prior_sigma"]}
    obs = jnp.zeros((3, 4))
    u, c = agent.sample(policy, params, obs, jax.random.PRNGKey(0))
    assert u.shape == (3, 4) and c.shape == (3,)
    np.testing.assert_allclose(c, 0.0, atol=1e-5)  # the policy is the prior: no KL
    a = agent.low_level(params, obs, u, jnp.int32(0), jax.random.PRNGKey(1))
    assert a.shape == (3, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="num_envs"):
        OnlineConfig(num_envs=0)
    with pytest.raises(ValueError, match="divide"):
        OnlineConfig(total_env_steps=100, chunk_env_steps=30)
    with pytest.raises(ValueError, match="multiple of num_envs"):
        schedule(OnlineConfig(total_env_steps=60, chunk_env_steps=30, num_envs=4), 10, 3000)
    with pytest.raises(ValueError, match="discount"):
        SACConfig(discount=1.5)
    for bad in (0.0, -1, True):  # a float zero and a bool are not ints
        with pytest.raises(ValueError, match="SACConfig.actor_start must be an int >= 0"):
            SACConfig(actor_start=bad)
    assert SACConfig(actor_start=0).actor_start == 0
    with pytest.raises(ValueError, match="demo"):
        method = make_bc_method(BC_TOY)
        make_train(OnlineConfig(warmup_steps=5), PointEnv(), method,
                   online_agent("bc", method))
    with pytest.raises(ValueError, match="no online"):
        online_agent("fist*", make_bc_method(BC_TOY))


def test_critic_layer_norm_bounds_q_off_the_data():
    """critic_layer_norm=1: a LayerNorm before each hidden activation, so Q(s, u) stays
    bounded as |u| grows (the plain MLP's Q grows linearly with it): the critic cannot
    promise ever more value far from the latents it was trained on."""
    from duskill_mjx.sac import make_action_agent, make_sac, tanh_gaussian_actor

    actor = tanh_gaussian_actor(2, hidden=16, depth=2)
    agent = make_action_agent(actor, 2)
    obs, u = jnp.ones((1, 4)), jnp.array([[0.6, -0.8]])
    for norm in (0, 1):
        sac = make_sac(agent, 4, SACConfig(hidden=16, depth=2, critic_layer_norm=norm))
        state = sac.init(jax.random.PRNGKey(0), actor.init(jax.random.PRNGKey(1), obs)["params"])
        assert ("LayerNorm_0" in state.critic) == bool(norm)
        q = [float(jnp.abs(sac.q_values(state.critic, obs, s * u)).max())
             for s in (1e3, 1e6)]
        if norm:
            assert q[1] < 2.0 * q[0] + 1.0, q  # saturates
        else:
            assert q[1] > 100.0 * q[0], q  # linear in |u|
    with pytest.raises(ValueError, match="SACConfig.critic_layer_norm"):
        SACConfig(critic_layer_norm=2)


def test_spirl_c_skill_model_starts_at_its_prior():
    from duskill_mjx.methods.spirl import SPiRLConfig, make_spirl, make_spirl_skill_model

    cfg = SPiRLConfig(hidden=16, depth=2, latent=4, horizon=3, obs_size=6, action_size=2)
    params = make_spirl(cfg, closed_loop=True).init(jax.random.PRNGKey(0))
    skill = make_spirl_skill_model(cfg)
    policy = skill.init_policy(params)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 6))
    z, kl = skill.sample_policy(policy, params, obs, jax.random.PRNGKey(2))
    assert z.shape == (5, 4) and kl.shape == (5,)
    np.testing.assert_allclose(np.asarray(kl), 0.0, atol=1e-6)  # pi == prior at the start
    moved = jax.tree.map(lambda x: x + 0.1, policy)
    assert float(skill.sample_policy(moved, params, obs, jax.random.PRNGKey(2))[1].min()) > 0
    a = skill.decode(params, obs, z * 100.0, jnp.int32(0), jax.random.PRNGKey(3))
    assert a.shape == (5, 2) and float(jnp.abs(a).max()) <= 1.0
    assert skill.mode_policy(policy, params, obs).shape == (5, 4)


# ---- per-run SAC settings (SACHyper) and sweeps ---------------------------------------------

def _core(config):
    from duskill_mjx.methods.bc import bc_actor
    from duskill_mjx.sac import make_action_agent, make_sac

    agent = make_action_agent(bc_actor(BC_TOY), BC_TOY.action_size)
    return agent, make_sac(agent, BC_TOY.obs_size, config)


def _batch(n=16, key=jax.random.PRNGKey(3)):
    from duskill_mjx.sac import Transition

    k1, k2, k3, k4 = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k1, (n, 4)),
                      action=jnp.tanh(jax.random.normal(k2, (n, 2))),
                      reward=jax.random.normal(k3, (n,)), terminal=jnp.zeros((n,)),
                      next_obs=jax.random.normal(k4, (n, 4)))


def test_actor_start_lets_the_critics_learn_alone_first():
    base = SACConfig(hidden=16, depth=1, batch_size=16)
    agent, sac = _core(dataclasses.replace(base, actor_start=2))
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    s0 = sac.init(jax.random.PRNGKey(1), actor)
    update = jax.jit(sac.update)
    s1, m1 = update(s0, None, _batch(), jax.random.PRNGKey(4))
    s2, m2 = update(s1, None, _batch(), jax.random.PRNGKey(5))
    s3, m3 = update(s2, None, _batch(), jax.random.PRNGKey(6))
    same = lambda a, b: all(np.array_equal(x, y) for x, y in  # noqa: E731
                            zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    for s in (s1, s2):  # updates 0 and 1: actor, temperature and their Adam states kept
        assert same(s.actor, s0.actor) and same(s.actor_opt, s0.actor_opt)
        assert float(s.log_alpha) == float(s0.log_alpha)
    assert not same(s1.critic, s0.critic) and not same(s2.critic, s1.critic)
    assert [float(m["actor_on"]) for m in (m1, m2, m3)] == [0.0, 0.0, 1.0]
    assert not same(s3.actor, s2.actor) and float(s3.log_alpha) != float(s2.log_alpha)
    # the default (0) moves the actor at the first update
    _, sac0 = _core(base)
    t1, _ = jax.jit(sac0.update)(sac0.init(jax.random.PRNGKey(1), actor), None, _batch(),
                                 jax.random.PRNGKey(4))
    assert not same(t1.actor, s0.actor)
    # alpha_lr 0: a fixed temperature
    _, sacf = _core(dataclasses.replace(base, alpha_lr=0.0))
    f1, _ = jax.jit(sacf.update)(sacf.init(jax.random.PRNGKey(1), actor), None, _batch(),
                                 jax.random.PRNGKey(4))
    assert float(f1.log_alpha) == float(s0.log_alpha) and not same(f1.actor, s0.actor)


def test_vmapped_runs_read_their_own_settings():
    """Two runs under one vmap, one of them with another SACConfig's SACHyper, equal each
    config's own learner run alone: the settings come from the state, not the closure."""
    from duskill_mjx.sac import sac_hyper

    base = SACConfig(hidden=16, depth=1, batch_size=16)
    other = dataclasses.replace(base, reward_scale=10.0, actor_lr=1e-3, init_alpha=0.5,
                                target_entropy=0.5)
    agent, sac = _core(base)
    _, sac_o = _core(other)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    k, kb, ku = jax.random.PRNGKey(1), jax.random.PRNGKey(2), jax.random.PRNGKey(3)
    hyper = jax.tree.map(lambda *x: jnp.stack(x), sac_hyper(agent, base), sac_hyper(agent, other))

    def three_updates(learner, *hyper):
        # a scan over the 3 updates (one copy of the update to compile, not three)
        def body(s, i):
            s, _ = learner.update(s, None, _batch(key=jax.random.fold_in(kb, i)),
                                  jax.random.fold_in(ku, i))
            return s, None

        return jax.lax.scan(body, learner.init(k, actor, *hyper), jnp.arange(3))[0]

    both = jax.jit(jax.vmap(lambda h: three_updates(sac, h)))(hyper)
    # each config's own learner (its closure's settings), both in one program
    alone = jax.jit(lambda: (three_updates(sac), three_updates(sac_o)))()
    for r, s in enumerate(alone):
        for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(jax.tree.map(lambda x: x[r], both))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert not np.allclose(both.log_alpha[0], both.log_alpha[1])


def test_awac_actor_moves_only_towards_replayed_actions():
    """awac_beta > 0: the actor regresses onto the replayed action with the larger
    advantage and stops there; the reparameterized update (awac_beta 0) follows the
    critic's gradient past every replayed action. Two runs (one per setting) under one
    vmap on a fixed one-step batch: half the rows a = -0.5 with reward 0, half a = +0.5
    with reward 1, every row terminal (Q's target is the reward)."""
    from duskill_mjx.sac import Transition, sac_hyper

    n = 32
    obs = jnp.ones((n, 4))
    batch = Transition(obs=obs, action=jnp.repeat(jnp.array([[-0.5], [0.5]]), n // 2, 0)
                       * jnp.ones((1, 2)), reward=jnp.repeat(jnp.array([0.0, 1.0]), n // 2),
                       terminal=jnp.ones((n,)), next_obs=obs)
    base = SACConfig(hidden=32, depth=2, batch_size=n, lr=1e-3, init_alpha=1e-3, alpha_lr=0.0)
    agent, sac = _core(base)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]
    hyper = jax.tree.map(lambda *x: jnp.stack(x), *[
        sac_hyper(agent, dataclasses.replace(base, awac_beta=b)) for b in (0.0, 0.1)])

    def train(h):
        def body(s, i):
            return sac.update(s, None, batch, jax.random.fold_in(jax.random.PRNGKey(2), i))
        s, m = jax.lax.scan(body, sac.init(jax.random.PRNGKey(1), actor, h), jnp.arange(1000))
        return (agent.mode(s.actor, None, obs[:1])[0], m["awac_weight_max"][-1],
                m["replay_gap"][-1], m["policy_spread"][-1])

    mode, w_max, gap, spread = jax.jit(jax.vmap(train))(hyper)
    mode = np.asarray(mode)
    # the replay's gap from the mode: half the rows at -0.5, half at +0.5, so the mean
    # distance is the mode's own value once it is past 0.5, and 0.5 at AWAC's 0.5
    np.testing.assert_allclose(np.asarray(gap), mode.mean(axis=1), atol=0.05)
    assert np.all(np.asarray(spread) > 0)
    assert np.all(mode[0] > 0.8), mode  # reparameterized: past the best replayed action
    np.testing.assert_allclose(mode[1], 0.5, atol=0.05)  # AWAC: at it
    # the weights' metric: 0 where the update is off; about 2 (the weight on half the rows,
    # shared unevenly since V(s) is one sample of pi per row)
    assert float(w_max[0]) == 0.0 and 1.5 < float(w_max[1]) < 3.0
    with pytest.raises(ValueError, match="SACConfig.awac_beta"):
        SACConfig(awac_beta=-0.1)


def test_awac_value_samples_average_v_and_leave_the_rest_alone():
    """AWAC's V(s) from more policy samples: on a batch of one state and two replayed
    actions, rows of one action share Q(s, u_D), so their weights differ only by V(s)'s
    noise; the largest weight falls towards its exact-V value with 4 and 32 samples.
    The reparameterized update (awac_beta 0) and the critics' step do not read it."""
    from duskill_mjx.sac import Transition

    n = 32
    obs = jnp.ones((n, 4))
    batch = Transition(obs=obs, action=jnp.repeat(jnp.array([[-0.5], [0.5]]), n // 2, 0)
                       * jnp.ones((1, 2)), reward=jnp.repeat(jnp.array([0.0, 1.0]), n // 2),
                       terminal=jnp.ones((n,)), next_obs=obs)
    actor = make_bc_method(BC_TOY).init(jax.random.PRNGKey(0))["policy"]

    def one_update(beta, samples):
        _, sac = _core(SACConfig(hidden=16, depth=2, batch_size=n, awac_beta=beta,
                                 awac_value_samples=samples))
        state = sac.init(jax.random.PRNGKey(1), actor)
        return (*jax.jit(sac.update)(state, None, batch, jax.random.PRNGKey(2)),
                jnp.min(sac.q_values(state.critic, obs[:2], batch.action[jnp.array([0, -1])]),
                        axis=0))

    (s1, m1, q), (_, m4, _), (s32, m32, _) = (one_update(0.1, k) for k in (1, 4, 32))
    # exact V: each row of one action weighs the same, the better action's rows
    # 2 r / (1 + r), r = exp(|Q(s, -0.5) - Q(s, 0.5)| / awac_beta) (B / (n / 2) = 2 at most)
    r = float(np.exp(abs(float(q[0] - q[1])) / 0.1))
    exact = 2 * r / (1 + r)
    w = [float(m["awac_weight_max"]) for m in (m1, m4, m32)]
    assert w[0] > w[1] > w[2] > exact and w[2] - exact < (w[0] - exact) / 3, (w, exact)
    for a, b in zip(jax.tree.leaves(s1.critic), jax.tree.leaves(s32.critic)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    (r1, _, _), (r32, _, _) = one_update(0.0, 1), one_update(0.0, 32)
    for a, b in zip(jax.tree.leaves(r1), jax.tree.leaves(r32)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="SACConfig.awac_value_samples"):
        SACConfig(awac_value_samples=0)


def test_warmup_kl_keeps_the_warm_up_near_the_prior(skill_setup):
    """The warm-up's loss L_rec + w x KL(pi || prior): weight 0 fits exactly as the few-shot
    loss alone does, a positive weight ends nearer the prior; per run in the online init
    (two runs, the same key and trajectory, weights 0 and 10); refused at the action level."""
    from duskill_mjx.fewshot import FewShotConfig, make_fewshot_fit
    from duskill_mjx.methods import make_method
    from duskill_mjx.sac import sac_hyper

    trainer, params = skill_setup
    agent, method = trainer.agent, make_method("duskill", TINY_SKILL)
    demos, cfg = _toy_demos(), FewShotConfig(steps=40, batch_size=8)
    reg = lambda pol, p, obs, key: agent.sample(pol, p, obs, key)[1]  # noqa: E731
    start = method.init_policy(params, None, None)
    key, idx = jax.random.PRNGKey(3), jnp.int32(0)
    plain, _ = jax.jit(make_fewshot_fit(method, demos, cfg))(params, start, idx, key)
    fit = jax.jit(make_fewshot_fit(method, demos, cfg, reg))
    zero, trace0 = fit(params, start, idx, key, 0.0)
    _, trace1 = fit(params, start, idx, key, 10.0)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(zero)):
        np.testing.assert_array_equal(a, b)
    assert float(trace1["cost"][-5:].mean()) < 0.5 * float(trace0["cost"][-5:].mean())
    np.testing.assert_allclose(trace0["loss"], trace0["rec"])

    hypers = [sac_hyper(agent, dataclasses.replace(SKILL_ONLINE.sac, warmup_kl=w))
              for w in (0.0, 10.0)]
    runs = _runs(params, 2).replace(hyper=jax.tree.map(lambda *x: jnp.stack(x), *hypers))
    init, _ = compiled_programs(trainer)
    state, warm = init(jnp.stack([jax.random.PRNGKey(5)] * 2), runs)
    warmed = jax.tree.map(lambda x: np.asarray(x)[:, 0], state.snapshots)  # slot 0, per run
    assert any(not np.array_equal(x[0], x[1]) for x in jax.tree.leaves(warmed))
    assert warm["warmup_loss_last"][0] != warm["warmup_loss_last"][1]
    bc = online_agent("bc", make_bc_method(BC_TOY))
    with pytest.raises(ValueError, match="warmup_kl=0.5 needs a skill-level agent"):
        sac_hyper(bc, SACConfig(warmup_kl=0.5))
    with pytest.raises(ValueError, match="SACConfig.warmup_kl"):
        SACConfig(warmup_kl=-1.0)


def test_sweep_settings_parse_validate_and_combine():
    from duskill_mjx.methods import make_method
    from train.online import parse_assignments
    from train.table2 import Table2Config, _log_groups, summarize, sweep_table, sweep_variants

    sweep = parse_assignments(["actor_start=0,500", "reward-scale=1,10"], many=True)
    assert sweep == (("actor_start", (0, 500)), ("reward_scale", (1.0, 10.0)))
    assert parse_assignments(["target_kl=2"], many=False) == (("target_kl", 2.0),)
    assert parse_assignments(["kl_to_warmup=0,1"], many=True) == (("kl_to_warmup", (0, 1)),)
    # a setting that shapes the program is one value for every run: --sac, not --sweep
    assert parse_assignments(["critic_layer_norm=1"], many=False) == (("critic_layer_norm", 1),)
    assert parse_assignments(["awac_value_samples=4"], many=False) == (("awac_value_samples", 4),)
    with pytest.raises(ValueError, match="awac_value_samples is one value for every run"):
        parse_assignments(["awac_value_samples=1,4"], many=True)
    with pytest.raises(ValueError, match="one value for every run"):
        parse_assignments(["critic_layer_norm=0,1"], many=True)
    for bad, match in ((["discount=0.9"], "unknown SAC setting 'discount'"),
                       (["actor_start=1.5"], "must be an int"), (["lr"], "NAME=VALUE"),
                       (["lr=1", "lr=2"], "twice")):
        with pytest.raises(ValueError, match=match):
            parse_assignments(bad, many=True)
    cfg = Table2Config(data="unused", out="unused", methods=("duskill",), levels=("level3",),
                       seeds=2, sweep=sweep)
    labels = [label for label, _ in sweep_variants(cfg)]
    assert labels == ["actor_start=0 reward_scale=1.0", "actor_start=0 reward_scale=10.0",
                      "actor_start=500 reward_scale=1.0", "actor_start=500 reward_scale=10.0"]
    with pytest.raises(ValueError, match="SACConfig.actor_start"):
        Table2Config(data="u", out="u", sweep=(("actor_start", (0, -1)),))
    with pytest.raises(ValueError, match="not a per-run"):
        Table2Config(data="u", out="u", sweep=(("hidden", (64,)),))
    # summarize groups the runs by variant (variant-major, 2 seeds each)
    runs = [dict(level="level3", seed=s, target="t", variant=label)
            for label in labels for s in (0, 1)]
    logs = [{"env_steps": [0] * 8, "eval_score": [0.0] * 6 + [1.0, 1.0]},
            {"env_steps": [5] * 8, "eval_score": [1, 1, 2, 2, 3, 3, 4, 2]}]
    # the log's groups: each (variant, level), in run order
    assert _log_groups(runs)[3] == ("actor_start=500 reward_scale=10.0, level3", [6, 7])
    assert _log_groups([dict(level="source"), dict(level="level3"), dict(level="source")]) == [
        ("source", [0, 2]), ("level3", [1])]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    finals = [v["levels"]["level3"]["mean"] for v in rec["variants"]]
    assert finals == [1.0, 2.0, 3.0, 3.0] and rec["levels"]["level3"]["mean"] == 1.0
    assert rec["variants"][3]["levels"]["level3"]["std"] == 1.0
    table = sweep_table({**rec, "device": "cpu"}, "level3")
    # final - 0: per run, so (4 - 1, 2 - 1) for the last variant's two seeds; a record
    # without eval_reached (before session 39) has no reached columns
    assert ("| actor_start=500 reward_scale=10.0 | 1.00 | 3.00 | 3.00 ± 1.00 | 2.00 ± 1.00 "
            "| — | — | — |") in table
    # with the learner's metrics, their medians over the variant's runs
    # (train: over the runs where a training episode ended; none did in variant 0), and
    # the stages reached, in or out of the constraint: the variant's mean, start and final
    logs[1].update(train_episodes=[0, 0] + [3] * 6, train_score=[0.0] * 6 + [1.0, 2.0],
                   train_reward=[0.25] * 8, alpha=[0.1] * 6 + [0.2, 0.4], cost=[5.0] * 8,
                   q=[1.0] * 8, critic_loss=[0.5] * 8, eval_reached=[1, 1, 2, 2, 3, 3, 4, 3])
    logs[0]["eval_reached"] = [0.0] * 6 + [2.0, 1.0]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    # (logs made before policy_spread and replay_gap: "—" for those two alone)
    assert rec["variants"][3]["levels"]["level3"]["learner"] == dict(
        train_score=1.5, train_reward=0.25, alpha=pytest.approx(0.3), cost=5.0, q=1.0,
        critic_loss=0.5, policy_spread=None, replay_gap=None)
    assert ("| 3.00 ± 1.00 | 2.00 ± 1.00 | 1.50 | 3.50 | 1.5 | 0.25 | 0.3 | 5 | 1 | 0.5 | — "
            "| — |" in sweep_table({**rec, "device": "cpu"}, "level3"))
    logs[1].update(policy_spread=[0.1] * 6 + [0.2, 0.4], replay_gap=[0.3] * 8)
    rec_new = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    assert ("| 0.5 | 0.3 | 0.3 |" in sweep_table({**rec_new, "device": "cpu"}, "level3"))
    assert rec["variants"][0]["levels"]["level3"]["learner"]["train_score"] is None
    assert "| 1.00 ± 0.00 | 1.00 ± 0.00 | 0.00 | 1.00 | — | 0.25 |" in sweep_table(
        {**rec, "device": "cpu"}, "level3")
    assert "card: cpu" in table


def test_sac_presets_apply_before_the_sac_items_and_reach_reproduce(tmp_path):
    import argparse

    from train.online import SAC_PRESETS, OnlineConfig, sac_preset
    from train.reproduce import reproduce
    from train.table2 import _common_args, _online_config

    p = argparse.ArgumentParser()
    _common_args(p)
    paper = _online_config(p.parse_args(["--data", "d"]), OnlineConfig())
    assert paper.sac == SACConfig()
    awac = _online_config(p.parse_args(["--data", "d", "--sac-preset", "awac"]),
                          OnlineConfig())
    assert {k: getattr(awac.sac, k) for k in SAC_PRESETS["awac"]} == SAC_PRESETS["awac"]
    assert awac.sac.awac_beta == 0.1 and awac.sac.dense_reward == 0.0
    # the preset's settings are what the explicit --sac items give (Table 2's records of
    # session 40 were made with the items, and they join a table run with the preset: --records)
    items = [f"{k}={v}" for k, v in SAC_PRESETS["awac"].items()]
    explicit = _online_config(p.parse_args(["--data", "d"] + sum((["--sac", i] for i in items),
                                                                 [])), OnlineConfig())
    assert explicit == awac
    # a --sac item overrides the preset's value; the other fields keep the base's
    over = _online_config(p.parse_args(["--data", "d", "--sac-preset", "awac", "--sac",
                                        "actor_lr=0.001"]),
                          OnlineConfig(sac=SACConfig(hidden=32)))
    assert over.sac.actor_lr == 0.001 and over.sac.awac_beta == 0.1 and over.sac.hidden == 32
    with pytest.raises(SystemExit):  # argparse refuses an unknown name
        p.parse_args(["--data", "d", "--sac-preset", "fast"])
    with pytest.raises(ValueError, match="unknown SAC preset 'fast'; known: paper, awac"):
        sac_preset("fast", SACConfig())
    with pytest.raises(ValueError, match="unknown SAC preset 'fast'"):  # before any part runs
        reproduce(str(tmp_path / "missing"), str(tmp_path / "out"), sac_preset="fast")
    assert not (tmp_path / "out").exists()


def test_table2_outputs_with_a_sweep_and_the_start_policy(tmp_path):
    """write_table2 with a sweep: table2.md shows the first variant and says so, every
    variant's curve per level goes to sweep_<method>.md, and the policy before the
    warm-up (start_score) gets its own line in both."""
    from duskill_mjx.methods import make_method
    from train.table2 import Table2Config, summarize, write_table2

    cfg = Table2Config(data="unused", out=str(tmp_path), methods=("duskill",), seeds=2,
                       targets_per_level=1, sweep=(("reward_scale", (1.0, 10.0)),))
    labels = ["reward_scale=1.0", "reward_scale=10.0"]
    runs = [dict(level=lv, seed=s, target=f"t_{lv}", variant=label)
            for label in labels for lv in ("source", "level3") for s in (0, 1)]
    n = len(runs)  # 8: variant-major, then level, then seed
    start = [1.0, 2.0, 0.0, 1.0] * 2  # the same start policy in both variants
    logs = [{"env_steps": [0] * n, "eval_score": [4.0] * n, "start_score": start},
            {"env_steps": [5] * n, "eval_score": [3, 3, 0, 0, 4, 4, 2, 3],
             "start_score": start}]
    rec = summarize(cfg, "duskill", make_method("duskill", TINY_SKILL), runs, logs)
    rec["device"] = "cpu"
    assert rec["levels"]["source"]["start"]["mean"] == 1.5
    write_table2(cfg, [rec], wall_s=1.0)
    table = (tmp_path / "table2.md").read_text()
    assert "| Source | not run | 4.00 ± 0.00 | 3.00 ± 0.00 |" in table  # the first variant
    assert "sweep's first variant (reward_scale=1.0)" in table
    assert "SAC: the paper's settings (reward_scale: the variant's).\n" in table
    assert "DuSkill Source 1.50 ± 0.50; DuSkill Target 0.50 ± 0.50" in table
    sweep = (tmp_path / "sweep_duskill.md").read_text()
    assert "| reward_scale=10.0 | 4.00 | 4.00 | 4.00 ± 0.00 |" in sweep  # Source
    assert "| reward_scale=10.0 | 4.00 | 2.50 | 2.50 ± 0.50 |" in sweep  # Level 3
    assert "DuSkill, level3, 2 seed(s)" in sweep and "DuSkill Target 0.50 ± 0.50" in sweep


def test_settings_note_names_what_differs_from_the_paper_and_the_preset():
    from duskill_base.files import jsonable
    from train.online import OnlineConfig, sac_preset
    from train.table2 import settings_note

    def note(online, swept=()):
        return settings_note(jsonable(dataclasses.asdict(online)), swept)

    assert note(OnlineConfig()) == "SAC: the paper's settings.\n"
    awac = OnlineConfig(sac=sac_preset("awac", SACConfig()))
    assert note(awac) == ("SAC settings other than the paper's: actor_lr=3e-05, alpha_lr=0, "
                          "actor_start=5000, init_alpha=1e-08, dense_reward=0, awac_beta=0.1 "
                          "(--sac-preset awac).\n")
    # one setting off the preset: no longer named as it; a swept name is the variants'
    off = dataclasses.replace(awac, updates_per_iteration=100,
                              sac=dataclasses.replace(awac.sac, actor_start=10000))
    assert note(off, ("actor_lr",)) == (
        "SAC settings other than the paper's: alpha_lr=0, actor_start=10000, init_alpha=1e-08, "
        "dense_reward=0, awac_beta=0.1 (actor_lr: the variant's); schedule other than the "
        "default: updates_per_iteration=100.\n")
    # an older record without a newer field reads it as its default
    old = jsonable(dataclasses.asdict(OnlineConfig()))
    del old["sac"]["dense_reward"]
    assert settings_note(old) == "SAC: the paper's settings.\n"


def test_table2_records_made_elsewhere_join_the_table(tmp_path, monkeypatch):
    """--records: a finished method's record of another call or machine fills its column
    without recomputing it; a record that does not fit this table is refused, naming why."""
    import json

    from duskill_base.files import jsonable
    from duskill_mjx.methods import make_method
    from train import table2
    from train.table2 import Table2Config, level_targets, load_records, run_table2, summarize

    cfg = Table2Config(data="unused", out=str(tmp_path / "out"), methods=("duskill", "bc"),
                       seeds=2, targets_per_level=1)

    def record(name, device, cfg=cfg):
        method = make_method(name)
        runs = [dict(level=lv, target=t.name, seed=cfg.seed + s, demo_trajectory=s)
                for lv, ts in level_targets(cfg).items() for t in ts for s in range(cfg.seeds)]
        logs = [{"env_steps": [k * 50_000] * len(runs), "eval_score": [4.0 - k / 2] * len(runs)}
                for k in range(7)]
        rec = summarize(cfg, name, method, runs, logs)
        return dict(rec, device=device, online=jsonable(dataclasses.asdict(cfg.online)),
                    config={"method": method.name,
                            **jsonable(dataclasses.asdict(method.config))})

    path = tmp_path / "duskill_result.json"
    path.write_text(json.dumps(record("duskill", "GPU-A")))
    computed = []
    monkeypatch.setattr(table2, "run_method", lambda cfg, name, log=print: (
        computed.append(name), record(name, "GPU-B"))[1])
    run_table2(cfg, log=lambda m: None, records=[str(path)])
    assert computed == ["bc"]  # DuSkill's column came from its record
    md = (tmp_path / "out" / "table2.md").read_text()
    assert "| Source | 1.00 ± 0.00 | 0.00 ± 0.00 | not run | 4.00 ± 0.00 | 1.00 ± 0.00 |" in md
    assert "Cards: GPU-A, GPU-B" in md and f"duskill from {path} on GPU-A" in md
    out = json.loads((tmp_path / "out" / "table2.json").read_text())
    assert out["methods"]["duskill"]["record_from"] == str(path)
    assert "record_from" not in out["methods"]["bc"]

    def refused(rec, match, cfg=cfg):
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(rec))
        with pytest.raises(ValueError, match=match):
            load_records(cfg, [str(p)])

    refused(record("duskill", "GPU-A", dataclasses.replace(cfg, seeds=3)),
            r"other settings \(seeds, runs\)")
    refused(dict(record("duskill", "GPU-A"), online={}), r"other settings \(online\)")
    # a record made before SACConfig.critic_layer_norm existed joins (its runs had none);
    # one of a run with it, or a table that asks for it, does not
    old = record("duskill", "GPU-A")
    del old["online"]["sac"]["critic_layer_norm"]
    path.write_text(json.dumps(old))
    assert list(load_records(cfg, [str(path)])) == ["duskill"]
    normed = dataclasses.replace(cfg, online=dataclasses.replace(
        cfg.online, sac=dataclasses.replace(cfg.online.sac, critic_layer_norm=1)))
    refused(old, r"other settings \(online\)", normed)
    refused(dict(record("duskill", "GPU-A"), finished=False), "unfinished")
    refused(dict(record("duskill", "GPU-A"), pretrain_steps=20_000),
            r"other settings \(pretrain_steps\)")
    refused(dict(record("duskill", "GPU-A"), runs=[{"level": "source"}]), "runs are not")
    refused(record("spirl-c", "GPU-A"), "which --methods lacks")
    refused({"format": "something else"}, "is not a duskill-mjx-online-v1 record")
    with pytest.raises(ValueError, match="two records of 'duskill'"):
        load_records(cfg, [str(path), str(path)])
    with pytest.raises(ValueError, match="cannot be combined with a sweep"):
        load_records(dataclasses.replace(cfg, sweep=(("reward_scale", (1.0, 10.0)),)),
                     [str(path)])
