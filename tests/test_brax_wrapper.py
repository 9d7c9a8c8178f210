"""CPU tests of envs.LaneTaskWrapper under brax's EpisodeWrapper and AutoResetWrapper:
lanes with their own sequence, domain and omega, kept across auto-resets, and the time
limit reported as brax's truncation. One chain (2 lanes, 3-step episodes) compiled once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

import envs
from duskill_base import xla

TASKS = [("puck-door-button-drawer", "wind", 8.0), ("door-drawer-button-puck", "energy", "0-2-4-6")]
ZEROS = jnp.zeros((2, 4))


@pytest.fixture(scope="module")
def env():
    # its default task is neither lane's: a lane that fell back to it would show
    return envs.make("drawer-puck-button-door", "speed", 4.0)


@pytest.fixture(scope="module")
def chain(env):
    wrapped = envs.wrap_lanes(env, TASKS, episode_length=3)
    return wrapped, xla.jit(wrapped.reset), xla.jit(wrapped.step)


def _set_task(state, **fields):
    task = state.pipeline_state.task.replace(**fields)
    return state.replace(pipeline_state=state.pipeline_state.replace(task=task))


def _done_truncation(state):
    return np.asarray(state.done).tolist(), np.asarray(state.info["truncation"]).tolist()


def test_chain_is_brax_wrappers(env, chain):
    wrapped, _, _ = chain
    assert isinstance(wrapped, AutoResetWrapper) and isinstance(wrapped.env, EpisodeWrapper)
    lanes = wrapped.env.env
    assert isinstance(lanes, envs.LaneTaskWrapper) and lanes.outer_time_limit
    assert wrapped.env.episode_length == 3 and lanes.num_lanes == 2
    assert wrapped.observation_size == envs.OBS_SIZE and wrapped.action_size == 4


def test_lanes_keep_their_tasks_across_auto_resets(env, chain):
    wrapped, reset, step = chain
    s0 = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    p0 = np.asarray(wrapped.privileged_state(s0))
    assert p0.shape == (2, envs.PRIVILEGED_SIZE)
    np.testing.assert_array_equal(s0.obs[:, 76:80], [[1, 0, 0, 0], [0, 0, 0, 1]])
    params = s0.pipeline_state.task.params
    np.testing.assert_array_equal(params.domain, [2, 1])
    np.testing.assert_array_equal(params.sequence, [[0, 3, 2, 1], [3, 1, 2, 0]])
    np.testing.assert_array_equal(params.omega, [[8, 8, 8, 8], [0, 2, 4, 6]])
    x0 = np.asarray(s0.obs[:, 0])
    s = s0
    for i in range(2):
        s = step(s, ZEROS)
        assert _done_truncation(s) == ([0, 0], [0, 0])
    dx = np.asarray(s.obs[:, 0]) - x0
    assert dx[0] > 1e-3 and abs(dx[1]) < 1e-3  # only the wind lane drifts
    assert np.asarray(s.pipeline_state.task.t).tolist() == [2, 2]
    s = step(s, ZEROS)  # the third step: EpisodeWrapper's limit, a truncation
    assert _done_truncation(s) == ([1, 1], [1, 1])
    # auto-reset: each lane back at its own first state, task and layout included
    assert np.asarray(s.pipeline_state.task.t).tolist() == [0, 0]
    np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(s0.obs))
    for a, b in zip(jax.tree.leaves(s.pipeline_state), jax.tree.leaves(s0.pipeline_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(wrapped.privileged_state(s)), p0)
    s = step(s, ZEROS)  # the second episode runs the same tasks
    assert np.asarray(s.done).tolist() == [0, 0]
    assert np.asarray(s.pipeline_state.task.t).tolist() == [1, 1]
    assert float(s.obs[0, 0] - x0[0]) > 1e-4 and abs(float(s.obs[1, 0] - x0[1])) < 1e-3
    np.testing.assert_array_equal(s.obs[:, 76:80], [[1, 0, 0, 0], [0, 0, 0, 1]])


def test_terminations_and_the_env_limit_under_the_chain(env, chain):
    """A true termination is done with truncation 0, mid-episode or on the limit's step;
    the env's own step limit, falling on EpisodeWrapper's, stays a truncation."""
    _, reset, step = chain
    s0 = reset(jax.random.split(jax.random.PRNGKey(1), 2))
    # lane 1's last stage runs out at the first step: it terminates and resets alone
    t = s0.pipeline_state.task
    s = step(_set_task(s0, stage=t.stage.at[1].set(3), stage_budget=t.stage_budget.at[1].set(1)),
             ZEROS)
    assert _done_truncation(s) == ([0, 1], [0, 0])
    assert np.asarray(s.pipeline_state.task.t).tolist() == [1, 0]
    assert np.asarray(s.pipeline_state.task.stage).tolist() == [0, 0]
    # lane 0 reaches the env's own limit on the chain's third step; lane 1 ends its last
    # stage on that step
    limit = env.config.episode_length
    t = s0.pipeline_state.task
    s = _set_task(s0, t=t.t.at[0].set(limit - 3), stage=t.stage.at[1].set(3),
                  stage_budget=t.stage_budget.at[1].set(3))
    for _ in range(2):
        s = step(s, ZEROS)
        assert np.asarray(s.done).tolist() == [0, 0]
    s = step(s, ZEROS)
    assert _done_truncation(s) == ([1, 1], [1, 0])


def test_bad_wrapper_inputs_raise(env):
    with pytest.raises(ValueError, match="episode_length 3001 is over the env's own limit of 3000"):
        envs.wrap_lanes(env, TASKS, episode_length=3001)
    for bad in (0, True, 2.5):
        with pytest.raises(ValueError, match=f"episode_length must be an integer >= 1, got {bad}"):
            envs.wrap_lanes(env, TASKS, episode_length=bad)
    with pytest.raises(ValueError, match="action_repeat must be an integer >= 1, got 0"):
        envs.wrap_lanes(env, TASKS, action_repeat=0)
    with pytest.raises(ValueError, match="tasks is empty"):
        envs.LaneTaskWrapper(env, [])
    with pytest.raises(ValueError, match="unknown sub-task 'fridge'"):
        envs.LaneTaskWrapper(env, [("puck-drawer-button-fridge", "speed", 1.0)])
    with pytest.raises(TypeError, match="lane 0's task must be"):
        envs.LaneTaskWrapper(env, ["puck-drawer-button-door"])
    with pytest.raises(ValueError, match="one lane axis"):
        envs.LaneTaskWrapper(env, envs.make_params())
    with pytest.raises(TypeError, match="reset_with_params"):
        envs.LaneTaskWrapper(object(), TASKS)
    with pytest.raises(TypeError, match=r"single-lane env, not VmapWrapper\(env\)"):
        envs.LaneTaskWrapper(VmapWrapper(env), TASKS)
    lanes = envs.LaneTaskWrapper(env, [envs.make_params(), dict(sequence="door-drawer-button-puck",
                                                               domain="wind", omega=2.0)])
    assert lanes.num_lanes == 2 and not lanes.outer_time_limit
    np.testing.assert_array_equal(lanes.params.domain, [0, 2])
    with pytest.raises(ValueError, match=r"one PRNG key per lane, shape \(2, 2\)"):
        lanes.reset(jax.random.split(jax.random.PRNGKey(0), 3))
    with pytest.raises(ValueError, match=r"one PRNG key per lane"):
        lanes.reset(jax.random.PRNGKey(0))
