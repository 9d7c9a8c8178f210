"""CPU tests of the multi-stage MJX environment (batch 1 to 2, short horizons).

Stage logic is tested by setting the state directly (e.g. closing the drawer in
``qpos``) and taking one step, with one compiled ``step`` shared by every test:
params, layout and stage counters are arrays in the state, so no test recompiles.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

import envs
from envs import domains as dom

ZERO = jnp.zeros(4)


@pytest.fixture(scope="module")
def env():
    return envs.make("drawer-puck-button-door", "speed", 4.0)


@pytest.fixture(scope="module")
def fns(env):
    return envs.jit(env.reset_with_params), envs.jit(env.step)


def _reset(fns, sequence="drawer-puck-button-door", domain="speed", omega=4.0, seed=0):
    reset, _ = fns
    return reset(jax.random.PRNGKey(seed), envs.make_params(sequence, domain, omega))


def _set_qpos(env, state, joint, value):
    data = state.pipeline_state.data
    adr = env.mj_model.joint(joint).qposadr[0]
    data = data.replace(qpos=data.qpos.at[adr].set(value))
    return state.replace(pipeline_state=state.pipeline_state.replace(data=data))


def _set_task(state, **fields):
    task = state.pipeline_state.task.replace(**fields)
    return state.replace(pipeline_state=state.pipeline_state.replace(task=task))


def test_shapes_and_finiteness(env, fns):
    _, step = fns
    s = _reset(fns)
    assert s.obs.shape == (envs.OBS_SIZE,) == (env.observation_size,)
    assert env.action_size == 4
    for _ in range(3):
        s = step(s, jnp.array([0.3, -0.2, 0.1, 1.0]))
    assert np.all(np.isfinite(np.asarray(s.obs)))
    assert np.isfinite(float(s.reward))
    assert float(s.done) == 0.0
    assert int(s.pipeline_state.task.t) == 3
    # The observation layout: hand, goals and active sub-task where documented.
    sl = envs.OBS_SLICES
    np.testing.assert_allclose(s.obs[sl["hand"]], s.pipeline_state.data.site_xpos[env._ids.tcp_site],
                               atol=1e-6)
    np.testing.assert_array_equal(s.obs[sl["active_subtask"]], [0, 1, 0, 0])  # drawer first
    assert set(s.metrics) >= {"stages_completed", "stage0_success", "stage0_steps", "stage0_energy"}


def test_reset_hand_and_layout(env, fns):
    s0, s1 = _reset(fns, seed=0), _reset(fns, seed=1)
    hand = np.asarray(s0.obs[envs.OBS_SLICES["hand"]])
    np.testing.assert_allclose(hand, env.config.hand_init, atol=2e-3)
    # Different keys draw different layouts; the previous frame starts as the frame.
    assert not np.allclose(s0.obs[envs.OBS_SLICES["puck_pos"]], s1.obs[envs.OBS_SLICES["puck_pos"]])
    np.testing.assert_array_equal(s0.obs[0:32], s0.obs[32:64])


def test_same_key_same_result(fns):
    _, step = fns
    outs = []
    for _ in range(2):
        s = _reset(fns, seed=3)
        for _ in range(3):
            s = step(s, jnp.array([1.0, 0.5, -0.5, 1.0]))
        outs.append(np.asarray(s.obs))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_kinematics_reset_steps_like_a_forward_reset(env, fns):
    """reset runs mjx.kinematics, not mjx.forward (a smaller program to compile): its
    positions are C MuJoCo's mj_forward of the same state in the lane's model (the object
    bases at the layout's positions), and the steps from it equal the steps from C's full
    forward. C's forward stands in for mjx.forward, which would cost a compile here."""
    import mujoco
    from mujoco import mjx

    from envs.render import _lane_mj_model

    _, step = fns
    s = _reset(fns, domain="wind", seed=4)
    d = s.pipeline_state.data
    m = _lane_mj_model(env, np.asarray(envs.base_positions(s.pipeline_state.task.layout)))
    md = mujoco.MjData(m)
    for name in ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart"):
        getattr(md, name)[:] = np.asarray(getattr(d, name))
    mujoco.mj_forward(m, md)
    for name in ("xpos", "xquat", "site_xpos"):  # what the observation reads (C computes
        # in float64: about 1e-7 apart)
        np.testing.assert_allclose(getattr(md, name), getattr(d, name), atol=1e-6, err_msg=name)
    # put_data's arrays are committed to the device and reset's are not, which would make
    # the shared step compile a second time: pass the same values uncommitted, as reset's.
    data = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), mjx.put_data(m, md))
    f = s.replace(pipeline_state=s.pipeline_state.replace(data=data))
    for a in ([1.0, 0.5, -0.5, 1.0], [-0.3, 0.2, 0.8, -1.0], [0.0, -1.0, 0.1, 1.0]):
        s, f = step(s, jnp.array(a)), step(f, jnp.array(a))
        np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(f.obs))
        np.testing.assert_array_equal(np.asarray(s.reward), np.asarray(f.reward))


def test_objects_sit_on_their_randomized_bases(env, fns):
    """The drawer handle, the button cap and the door handle move with the bases the
    layout draws, at reset and after steps (v1-v4 of the env drew the bases as mocap
    bodies, which MJX does not move their children with)."""
    _, step = fns
    ids = env._ids
    sites = (ids.drawer_site, ids.button_site, ids.door_site)
    offsets, starts, bases = [], [], []
    for seed in (0, 1):
        s = _reset(fns, seed=seed)
        starts.append(s)
        bases.append(np.asarray(envs.base_positions(s.pipeline_state.task.layout)))
        for _ in range(2):
            xs = np.asarray(s.pipeline_state.data.site_xpos)[list(sites)]
            offsets.append(xs - bases[-1])  # each object's site relative to its base
            s = step(s, ZERO)
    np.testing.assert_allclose(offsets, np.broadcast_to(offsets[0], np.shape(offsets)), atol=1e-4)
    (s0, s1), (b0, b1) = starts, bases
    assert np.all(np.abs(b0 - b1)[:, :2].max(axis=1) > 1e-3), (b0, b1)  # every base moved
    for name in ("drawer_handle_pos", "button_cap_pos", "door_handle_pos"):
        sl = envs.OBS_SLICES[name]
        assert np.abs(np.asarray(s0.obs[sl]) - np.asarray(s1.obs[sl])).max() > 1e-3, name


def test_wind_moves_hand_by_omega(env, fns):
    _, step = fns
    dx = {}
    for omega in (0.0, 2.0, 4.0, 8.0):
        s = _reset(fns, domain="wind", omega=omega)
        x0 = float(s.obs[0])
        for _ in range(15):
            s = step(s, ZERO)
        dx[omega] = float(s.obs[0]) - x0
        assert float(s.metrics["wind_force"]) == pytest.approx(
            float(dom.wind_force(env.config.domain, dom.WIND, jnp.float32(omega), jnp.int32(14))),
            rel=1e-5)
    assert abs(dx[4.0]) < 1e-3  # calm
    assert dx[0.0] < -0.02 and dx[8.0] > 0.02  # opposite directions at the two ends
    assert dx[0.0] < dx[2.0] < 0  # stronger further from 4
    # Speed domain: no wind at all.
    s = _reset(fns, domain="speed", omega=8.0)
    x0 = float(s.obs[0])
    for _ in range(5):
        s = step(s, ZERO)
    assert abs(float(s.obs[0]) - x0) < 1e-3


def test_stage_counts_within_speed_cap_and_budget(env, fns):
    _, step = fns
    s = _reset(fns)  # drawer first, speed domain
    s = step(_set_qpos(env, s, "drawer_slide", 0.0), ZERO)
    t = s.pipeline_state.task
    assert bool(t.success[0]) and bool(t.completed[0])
    assert int(t.stage) == 1
    assert float(s.metrics["stages_completed"]) == 1.0
    assert float(s.metrics["stages_reached"]) == 1.0
    assert float(s.metrics["reward_stage"]) == 1.0
    # The next stage's sub-task is the puck now.
    np.testing.assert_array_equal(s.obs[envs.OBS_SLICES["active_subtask"]], [1, 0, 0, 0])


def test_speed_breach_voids_the_stage(env, fns):
    _, step = fns
    s = _reset(fns, omega=2.0)
    # Make the measured hand speed 0.1 m / 12.5 ms = 8 m/s, far over the cap: ignored
    # in the stage's first steps (grace), a breach after them.
    grace = env.config.speed_grace_steps
    prev = s.pipeline_state.task.prev_frame
    s1 = step(_set_task(s, prev_frame=prev.at[0].add(-0.1)), ZERO)
    assert not bool(s1.pipeline_state.task.speed_breach)
    s = _set_task(s, prev_frame=prev.at[0].add(-0.1), stage_step=jnp.int32(grace))
    s = step(s, ZERO)
    assert bool(s.pipeline_state.task.speed_breach)
    assert float(s.metrics["hand_speed"]) > float(dom.speed_cap(env.config.domain, 2.0))
    s = step(_set_qpos(env, s, "drawer_slide", 0.0), ZERO)
    t = s.pipeline_state.task
    assert bool(t.success[0]) and not bool(t.completed[0])
    assert int(t.stage) == 1 and float(s.metrics["stages_completed"]) == 0.0
    # reached all the same (what online evaluation reports beside the score), with the
    # stage's shaping but not its +1
    assert float(s.metrics["stages_reached"]) == 1.0 and float(s.metrics["reward_stage"]) == 0.0
    assert not bool(t.speed_breach)  # reset for the next stage


def test_time_budget_ends_stage(env, fns):
    _, step = fns
    s = _reset(fns)
    budget = int(s.pipeline_state.task.stage_budget)
    assert budget == int(s.pipeline_state.task.budgets[0]) > env.config.domain.budget_base
    s = step(_set_task(s, stage_step=jnp.int32(budget - 1)), ZERO)
    t = s.pipeline_state.task
    assert int(t.stage) == 1 and not bool(t.success[0]) and not bool(t.completed[0])
    assert int(t.steps[0]) == budget
    # A stage finished on its last budgeted step still counts.
    s = _reset(fns)
    s = _set_task(s, stage_step=jnp.int32(budget - 1))
    s = step(_set_qpos(env, s, "drawer_slide", 0.0), ZERO)
    assert bool(s.pipeline_state.task.completed[0])


def test_budget_shrinks_with_omega_in_speed_and_energy(fns):
    for domain in ("speed", "energy"):
        b = [int(_reset(fns, domain=domain, omega=o).pipeline_state.task.stage_budget)
             for o in (0.0, 4.0, 8.0)]
        assert b[0] > b[1] > b[2], (domain, b)
    wind = [int(_reset(fns, domain="wind", omega=o).pipeline_state.task.stage_budget)
            for o in (0.0, 8.0)]
    assert wind[0] == wind[1]


def test_energy_capacity_decides(env, fns):
    _, step = fns
    cap = float(dom.energy_capacity(env.config.domain, 4.0))
    s = _reset(fns, domain="energy")
    tau = env.config.domain.energy_filter_steps
    a = jnp.array([0.3, -0.4, 0.0, 1.0])
    s1 = step(s, a)  # the stage's first action: the hand-over restarts the drive, not charged
    assert float(s1.pipeline_state.task.stage_energy) == 0.0
    np.testing.assert_allclose(s1.pipeline_state.task.drive, a[:3])
    s1 = step(s1, a + jnp.array([0.3, -0.4, 0.0, 0.0]))  # the drive moves 1/tau of the way
    assert float(s1.pipeline_state.task.stage_energy) == pytest.approx(0.25 / tau ** 2,
                                                                       rel=1e-5)
    # Alternating noise on a constant command costs a small fraction of its raw changes.
    s1, raw, prev = s, 0.0, a
    for i in range(12):
        ai = a + jnp.array([0.02, -0.02, 0.02, 0.0]) * (-1) ** i
        s1, raw, prev = step(s1, ai), raw + (float(jnp.sum((ai - prev)[:3] ** 2)) if i else 0), ai
    assert 0 < float(s1.pipeline_state.task.stage_energy) < raw / 20
    for energy, counted in ((cap * 0.5, True), (cap * 1.01, False)):
        s1 = _set_task(s, stage_energy=jnp.float32(energy))
        s1 = step(_set_qpos(env, s1, "drawer_slide", 0.0), ZERO)
        t = s1.pipeline_state.task
        assert bool(t.success[0]) and bool(t.completed[0]) == counted
        assert float(t.energy[0]) == pytest.approx(energy, rel=1e-5)
    # The same energy in the speed domain does not matter.
    s1 = _set_task(_reset(fns, domain="speed"), stage_energy=jnp.float32(cap * 10))
    s1 = step(_set_qpos(env, s1, "drawer_slide", 0.0), ZERO)
    assert bool(s1.pipeline_state.task.completed[0])


def test_stage_order_is_enforced(env, fns):
    _, step = fns
    s = _reset(fns, sequence="puck-drawer-button-door")
    # Closing the drawer while the puck stage is active completes nothing.
    s = step(_set_qpos(env, s, "drawer_slide", 0.0), ZERO)
    t = s.pipeline_state.task
    assert int(t.stage) == 0 and not bool(np.any(t.success))
    # The puck at its goal completes stage 0; the drawer, already closed, then stage 1.
    goal = np.asarray(t.layout.puck_goal)
    s = _set_qpos(env, s, "puck_x", goal[0])
    s = step(_set_qpos(env, s, "puck_y", goal[1]), ZERO)
    assert int(s.pipeline_state.task.stage) == 1
    s = step(s, ZERO)
    t = s.pipeline_state.task
    assert int(t.stage) == 2 and list(np.asarray(t.completed)) == [True, True, False, False]


def test_episode_ends_after_last_stage(env, fns):
    _, step = fns
    s = _reset(fns)
    s = _set_task(s, stage=jnp.int32(3), stage_budget=jnp.int32(1))
    s = step(s, ZERO)
    assert int(s.pipeline_state.task.stage) == 4 and float(s.done) == 1.0
    assert np.all(np.asarray(s.obs[envs.OBS_SLICES["active_subtask"]]) == 0)


def test_nonfinite_physics_is_flagged_and_contained(env, fns):
    _, step = fns
    s = _reset(fns)
    data = s.pipeline_state.data
    s = s.replace(pipeline_state=s.pipeline_state.replace(
        data=data.replace(qvel=data.qvel.at[:].set(3e38))))
    s = step(s, ZERO)
    assert float(s.metrics["nonfinite"]) == 1.0 and float(s.done) == 1.0
    assert np.all(np.isfinite(np.asarray(s.obs))) and np.isfinite(float(s.reward))
    # A non-finite action is treated as zero.
    s = step(_reset(fns), jnp.array([jnp.nan, 0.0, 0.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(s.obs)))


def test_brax_wrappers_and_mixed_lanes(env):
    """One vmapped program steps lanes with different sequences and domains."""
    wrapped = AutoResetWrapper(EpisodeWrapper(VmapWrapper(env), episode_length=3, action_repeat=1))
    reset, step = envs.jit(wrapped.reset), envs.jit(wrapped.step)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    s = reset(keys)
    params = envs.stack_params([envs.make_params("puck-door-button-drawer", "wind", 8.0),
                                envs.make_params("door-drawer-button-puck", "energy", "0-2-4-6")])
    sim = s.pipeline_state.replace(task=s.pipeline_state.task.replace(params=params))
    s = s.replace(pipeline_state=sim, info={**s.info, "first_pipeline_state": sim})
    x0 = np.asarray(s.obs[:, 0])
    for _ in range(2):
        s = step(s, jnp.zeros((2, 4)))
    assert s.obs.shape == (2, envs.OBS_SIZE)
    np.testing.assert_array_equal(s.obs[:, 76:80], [[1, 0, 0, 0], [0, 0, 0, 1]])
    dx = np.asarray(s.obs[:, 0]) - x0
    assert dx[0] > 1e-3 and abs(dx[1]) < 1e-3  # only the wind lane drifts
    assert np.asarray(s.pipeline_state.task.t).tolist() == [2, 2]
    s = step(s, jnp.zeros((2, 4)))  # third step: the episode wrapper ends both lanes
    assert np.asarray(s.done).tolist() == [1.0, 1.0]
    # AutoReset restored the stage machine too (task.t back to 0) and kept the params.
    assert np.asarray(s.pipeline_state.task.t).tolist() == [0, 0]
    np.testing.assert_array_equal(s.pipeline_state.task.params.domain, [2, 1])


@pytest.mark.parametrize("kwargs, match", [
    (dict(sequence="puck-drawer-button-fridge"), "unknown sub-task 'fridge'"),
    (dict(sequence="puck-drawer-button-puck"), "repeats sub-task"),
    (dict(sequence="puck-drawer-button"), "has 3 sub-tasks"),
    (dict(domain="gravity"), "unknown domain 'gravity'"),
    (dict(omega=8.5), "outside"),
    (dict(omega=-1.0), "outside"),
    (dict(omega=[1.0, 2.0, 3.0]), "has 3 values"),
    (dict(omega="2-6-x-6"), "not a number"),
    (dict(omega=float("nan")), "outside"),
])
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        envs.make(**kwargs)


def test_bad_action_shape_raises(env, fns):
    s = _reset(fns)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        env.step(s, jnp.zeros(3))


def test_bad_batched_params_raise():
    good = envs.make_params()
    with pytest.raises(ValueError, match="outside"):
        envs.check_params(good.replace(omega=good.omega.at[2].set(9.0)))
    with pytest.raises(ValueError, match="repeats"):
        envs.check_params(good.replace(sequence=jnp.array([0, 0, 1, 2])))


def test_config_validation():
    with pytest.raises(ValueError, match="n_substeps"):
        envs.EnvConfig(n_substeps=0)
    with pytest.raises(ValueError, match="speed_lo"):
        envs.DomainConfig(speed_lo=0.0)


def test_mjx_jit_hands_its_options_to_xla(monkeypatch):
    """envs.jit is jax.jit plus MJX_CPU_COMPILER_OPTIONS on a CPU: the three call forms
    compute what jax.jit does, the options reach XLA's compiler (an option XLA does not
    know fails the compile, which it could not if they were dropped), and where this
    jaxlib does not take one, envs.jit warns and compiles with XLA's defaults."""
    taken = jax.default_backend() == "cpu" and envs.xla_options._cpu_takes(
        tuple(sorted(envs.MJX_CPU_COMPILER_OPTIONS.items())))  # False where a jaxlib lacks one
    assert envs.mjx_compiler_options() == (envs.MJX_CPU_COMPILER_OPTIONS if taken else None)

    def f(x, n):
        return x * n

    x = jnp.arange(3.0)
    for jitted in (envs.jit(f, static_argnames="n"), envs.jit(static_argnames="n")(f)):
        np.testing.assert_array_equal(jitted(x, n=2), x * 2)
    np.testing.assert_array_equal(envs.jit(lambda v: v + 1)(x), x + 1)
    # traced into another program (as run_online's eval_shape of init does): plain jax.jit
    g = envs.jit(lambda v: v * 3.0)
    assert jax.eval_shape(g, x).shape == (3,) and g.eval_shape(x).shape == (3,)
    np.testing.assert_array_equal(jax.jit(lambda v: g(v) + 1)(x), x * 3 + 1)
    assert "mul" in str(jax.make_jaxpr(g)(x))
    if jax.default_backend() == "cpu":
        bogus = {"xla_no_such_option_of_duskill_mjx": True}
        monkeypatch.setattr(envs.xla_options, "MJX_CPU_COMPILER_OPTIONS", bogus)
        # an option this jaxlib does not take is dropped, with a warning naming it ...
        with pytest.warns(UserWarning, match="xla_no_such_option_of_duskill_mjx"):
            assert envs.mjx_compiler_options() is None
        np.testing.assert_array_equal(envs.jit(lambda v: v - 1)(x), x - 1)
        # ... and one it takes reaches XLA's compiler: told that the bogus one is taken,
        # envs.jit hands it on and the compile fails on it
        monkeypatch.setattr(envs.xla_options, "_cpu_takes", lambda options: True)
        with pytest.raises(Exception, match="xla_no_such_option_of_duskill_mjx"):
            envs.jit(lambda v: v - 2)(x)


def test_in_background_returns_the_result_or_raises_its_error():
    """envs.in_background runs its function on another thread at once (the caller goes on
    before the result is asked for) and gives back its result, or raises its error."""
    import threading

    started, release, names = threading.Event(), threading.Event(), []

    def work(a, b):
        names.append(threading.current_thread().name)
        started.set()
        assert release.wait(10), "the caller never released the worker"
        return a + b

    result = envs.in_background(work, 2, 3, name="test-compile")
    assert started.wait(10), "the worker did not start before its result was asked for"
    release.set()
    assert result() == 5 and names[0].startswith("test-compile")
    assert names[0] != threading.current_thread().name
    x = jnp.arange(3.0)
    compiled = envs.in_background(lambda: jax.jit(lambda v: v * 2).lower(x).compile())()
    np.testing.assert_array_equal(compiled(x), x * 2)

    def fail():
        raise ValueError("bad shape 7")

    with pytest.raises(ValueError, match="bad shape 7"):
        envs.in_background(fail)()
