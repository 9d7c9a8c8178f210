"""Evaluation rollouts of a method's policy in the MJX env: a tiny untrained one, and the
scripted expert, whose score the evaluator must count."""

import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from duskill_mjx.config import DuSkillConfig
from duskill_mjx.evaluate import (EvalConfig, evaluate_runs, evaluation_program_ahead,
                                  make_method_evaluator)
from duskill_mjx.method import Method
from duskill_mjx.methods import make_method
from envs.observation import OBS_SLICES
from experts.scripted import expert_action

CFG = DuSkillConfig(hidden=8, depth=1, horizon=4, latent_rho=2, latent_sigma=2,
                    diffusion_steps=3)


def test_evaluator_runs_and_is_deterministic():
    env = envs.MultiStageEnv()
    method = make_method("duskill", CFG)
    skill = jax.jit(method.init)(jax.random.PRNGKey(0))
    policy = method.init_policy(skill, None, None)
    # Two runs (leading axis R = 2, vmapped as every level is on a GPU: lanes_per_call 2)
    # playing one episode each (E = 1: map_local runs a single lane unbatched), so the trace
    # batches the MJX step once, over the runs.
    config = EvalConfig(max_steps=8, chunk=4, lanes_per_call=2)
    evaluate = make_method_evaluator(env, method, config)
    params, policy = jax.tree.map(lambda x: np.broadcast_to(x, (2,) + x.shape), (skill, policy))
    task = envs.make_params("drawer-puck-button-door", "wind", 2.0)
    tasks = jax.tree.map(lambda x: np.broadcast_to(x, (2, 1) + x.shape), task)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)[:, None]
    a = jax.device_get(evaluate(params, policy, keys, tasks))
    b = jax.device_get(evaluate(params, policy, keys, tasks))
    assert a.t.shape == (2, 1) and a.t.tolist() == [[8], [8]]
    np.testing.assert_array_equal(a.prev_frame, b.prev_frame)
    assert not np.array_equal(a.prev_frame[0, 0], a.prev_frame[1, 0])  # each its own key
    assert np.all(np.isfinite(a.prev_frame)) and np.all(np.abs(a.prev_action) <= 1.0)
    assert not np.any(a.nonfinite)

    # The program compiled ahead from shapes alone (as a table does before it pretrains)
    # plays the same episodes as the one compiled for the arrays themselves; the wait for
    # it is counted as compile time, the episodes as run time, both within the call.
    spec = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    run_tasks = jax.tree.map(lambda x: np.broadcast_to(x, (2,) + x.shape), task)
    program = evaluation_program_ahead(env, method, jax.tree.map(spec, params),
                                       jax.tree.map(spec, policy), run_tasks, spec(keys), config)
    program()  # compiled before the call, so that the wait below is the sleep alone
    waited = lambda: (time.sleep(0.3), program())[1]
    times = {}
    t0 = time.perf_counter()
    c = jax.device_get(evaluate_runs(env, method, params, policy, run_tasks, keys, config,
                                     times=times, program=waited))
    wall = time.perf_counter() - t0
    np.testing.assert_array_equal(a.prev_frame, c.prev_frame)
    assert sorted(times) == ["compile_s", "run_s"]
    assert 0.3 <= times["compile_s"] < 1.3, times
    assert 0.0 < times["run_s"] and times["compile_s"] + times["run_s"] <= wall, (times, wall)


def _scripted_method() -> Method:
    """The matched scripted expert as a Method: its policy is the run's task (the expert
    knows the lane's domain and omega) and a flag, 0 for a policy that does nothing (zero
    actions). The active stage comes from the observation's sub-task one-hot; the stage
    step and the previous action, which the expert reads only in the energy domain, are
    left at values that change nothing elsewhere."""
    env_config = envs.MultiStageEnv().config

    def act(params, policy, obs, t, carry, key):
        active = jnp.argmax(obs[OBS_SLICES["active_subtask"]])
        stage = jnp.argmax(policy["task"].sequence == active)
        task = SimpleNamespace(params=policy["task"], stage=stage, stage_step=jnp.int32(1),
                               t=t, prev_action=jnp.zeros(4))
        return policy["acts"] * expert_action(obs, task, env_config), carry

    return Method(name="scripted expert", config=None, horizon=1, init=None,
                  pretrain_loss=None, init_policy=None, fewshot_loss=None,
                  init_carry=lambda: jnp.zeros(()), act=act)


def test_evaluator_scores_the_expert_four_stages_and_doing_nothing_none():
    """Run 0 is the expert (speed, omega 8: about 370 steps for its four stages), run 1
    does nothing until the 500-step cap; the evaluator counts 4 and 0 completed stages."""
    env = envs.MultiStageEnv()
    method = _scripted_method()
    tasks = envs.stack_params([envs.make_params("puck-drawer-button-door", "speed", 8.0)] * 2)
    policy = dict(task=tasks, acts=jnp.array([1.0, 0.0]))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)[:, None]
    final = jax.device_get(evaluate_runs(env, method, jnp.zeros(2), policy, tasks, keys,
                                         EvalConfig(max_steps=500, chunk=50)))
    assert np.asarray(final.completed).sum(-1).tolist() == [[4], [0]]
    assert final.t[0, 0] < 500 and final.t[1, 0] == 500  # the expert's episode ended early
    assert np.asarray(final.success).sum(-1).tolist() == [[4], [0]]


def test_size_mismatch_raises():
    env = envs.MultiStageEnv()
    method = make_method("duskill", DuSkillConfig(obs_size=10))
    with pytest.raises(ValueError, match="do not match the env"):
        make_method_evaluator(env, method)


def test_bad_eval_config_raises():
    with pytest.raises(ValueError, match="chunk"):
        EvalConfig(chunk=0)
    with pytest.raises(ValueError, match="lanes_per_call"):
        EvalConfig(lanes_per_call=0)


def test_stage_outcomes_explains_failures():
    from types import SimpleNamespace

    from duskill_mjx.evaluate import stage_outcomes
    from envs import domains as dom

    cfg = dom.DomainConfig()
    task = SimpleNamespace(
        success=np.array([[1, 1, 0, 1], [1, 0, 0, 0]], bool),
        completed=np.array([[1, 0, 0, 1], [1, 0, 0, 0]], bool),
        stage=np.array([4, 1]),  # episode 1 was cut off during its second stage
        energy=np.array([[0.5 * cfg.energy_lo, 1.0, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0]]),
        params=SimpleNamespace(omega=np.array([[0.0, 4.0, 8.0, 0.0]] * 2, np.float32)))
    o = stage_outcomes(task, cfg)
    assert o["reached"].tolist() == [3, 1]
    assert o["over_constraint"].tolist() == [1, 0]  # stage 1 of episode 0
    assert o["timed_out"].tolist() == [1, 0]  # stage 2 of episode 0 ended unreached
    assert o["cut_off"].tolist() == [False, True]
    np.testing.assert_allclose(o["energy_ratio"][0, 0], 0.5, rtol=1e-6)
    assert np.isnan(o["energy_ratio"][1, 1:]).all()  # stages that never ended


def test_stage_breakdown_counts_each_stage_once_by_group():
    from types import SimpleNamespace

    from duskill_mjx.evaluate import STAGE_FATES, stage_breakdown

    # Episode 0 ended all four stages: completed, over the cap, timed out, completed.
    # Episode 1 completed its first stage and was cut off in its second. Episode 2 (not
    # picked below) only feeds the whole-batch count.
    task = SimpleNamespace(
        success=np.array([[1, 1, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0]], bool),
        completed=np.array([[1, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0]], bool),
        stage=np.array([4, 1, 4]),
        params=SimpleNamespace(
            omega=np.array([[0, 4, 8, 0], [8, 8, 4, 0], [2, 2, 2, 2]], np.float32),
            sequence=np.array([[0, 1, 2, 3], [3, 2, 1, 0], [0, 1, 2, 3]], np.int32)))
    b = stage_breakdown(task, runs=[0, 1])
    assert set(b["by_omega"]) == {"0", "4", "8"}  # omega 2 is only in the unpicked episode
    assert b["by_omega"]["8"] == dict(stages=3, completed=1, over_constraint=0, timed_out=1,
                                      cut_off=1, not_begun=0)
    assert b["by_omega"]["4"] == dict(stages=2, completed=0, over_constraint=1, timed_out=0,
                                      cut_off=0, not_begun=1)
    assert b["by_subtask"]["door"] == dict(stages=2, completed=2, over_constraint=0,
                                           timed_out=0, cut_off=0, not_begun=0)
    assert b["by_subtask"]["button"]["cut_off"] == 1  # episode 1's second stage
    assert b["by_position"]["4"]["not_begun"] == 1
    assert b["by_subtask_omega"]["button 8"] == dict(stages=2, completed=0, over_constraint=0,
                                                     timed_out=1, cut_off=1, not_begun=0)
    assert b["by_subtask_omega"]["door 0"]["completed"] == 1  # episode 0's last stage
    # sequences 0-1-2-3 and 3-2-1-0: the door (3) 4th in episode 0, 1st in episode 1
    assert set(b["by_subtask_position"]) == {"puck 1", "drawer 2", "button 3", "door 4",
                                             "door 1", "button 2", "drawer 3", "puck 4"}
    assert b["by_subtask_position"]["door 4"]["completed"] == 1
    assert b["by_subtask_position"]["button 2"]["cut_off"] == 1
    for groups in b.values():  # every stage has exactly one fate
        for g in groups.values():
            assert sum(g[f] for f in STAGE_FATES) == g["stages"]
        assert sum(g["stages"] for g in groups.values()) == 8
    whole = stage_breakdown(task)
    assert whole["by_omega"]["2"]["timed_out"] == 4
    assert sum(g["stages"] for g in whole["by_position"].values()) == 12
