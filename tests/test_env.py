"""CPU tests of the multi-stage MJX environment (batch 1 to 2, short horizons).

Stage logic is tested by setting the state directly (e.g. closing the drawer in
``qpos``) and taking one step, with one compiled ``step`` shared by every test:
params, layout and stage counters are arrays in the state, so no test recompiles.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from duskill_base import xla
from envs import domains as dom

ZERO = jnp.zeros(4)


@pytest.fixture(scope="module")
def env():
    return envs.make("drawer-puck-button-door", "speed", 4.0)


@pytest.fixture(scope="module")
def fns(env):
    return xla.jit(env.reset_with_params), xla.jit(env.step)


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


def test_step_limit_is_a_truncation(env, fns):
    """The env's own step limit ends the episode as brax's EpisodeWrapper does: done 1 and
    info['truncation'] 1; a true termination keeps truncation 0, on the limit's step too."""
    _, step = fns
    limit = env.config.episode_length
    s = _reset(fns)
    assert float(s.info["truncation"]) == 0.0
    s1 = step(s, ZERO)
    assert float(s1.done) == 0.0 and float(s1.info["truncation"]) == 0.0
    s1 = step(_set_task(s, t=jnp.int32(limit - 1)), ZERO)
    assert int(s1.pipeline_state.task.t) == limit
    assert float(s1.done) == 1.0 and float(s1.info["truncation"]) == 1.0
    # the last stage ends on the limit's step: a termination
    s1 = step(_set_task(s, t=jnp.int32(limit - 1), stage=jnp.int32(3), stage_budget=jnp.int32(1)),
              ZERO)
    assert float(s1.done) == 1.0 and float(s1.info["truncation"]) == 0.0
    # ... and before it
    s1 = step(_set_task(s, stage=jnp.int32(3), stage_budget=jnp.int32(1)), ZERO)
    assert float(s1.done) == 1.0 and float(s1.info["truncation"]) == 0.0
    # info entries of outer wrappers pass through
    s1 = step(s.replace(info={**s.info, "steps": jnp.float32(5)}), ZERO)
    assert float(s1.info["steps"]) == 5.0


def _privileged(env, s):
    p = np.asarray(env.privileged_state(s))
    assert p.shape == (envs.PRIVILEGED_SIZE,) == (env.privileged_size,) and p.dtype == np.float32
    return {name: p[sl] for name, sl in envs.PRIVILEGED_SLICES.items()}


def test_privileged_state_layout():
    sizes = [sl.stop - sl.start for sl in envs.PRIVILEGED_SLICES.values()]
    starts = [sl.start for sl in envs.PRIVILEGED_SLICES.values()]
    assert starts == list(np.cumsum([0] + sizes[:-1])) and sum(sizes) == envs.PRIVILEGED_SIZE
    assert set(envs.PRIVILEGED_SLICES) >= {"stage_time_used", "speed_breach", "energy_used",
                                           "stage_omega", "wind_force"}


def test_privileged_state_fields_follow_the_stage_machine(env, fns):
    """Each field of the privileged state against the env's own state: the time used in
    the stage over its budget, the breach latch, the energy over the capacity, the stage's
    omega, the wind force the next step applies, and the task; across a stage hand-over."""
    _, step = fns
    cfg, dcfg = env.config, env.config.domain
    omegas = np.array([2.0, 6.0, 1.0, 7.0], np.float32)
    for domain in ("speed", "energy", "wind"):
        s = _reset(fns, domain=domain, omega="2-6-1-7", seed=5)
        obs0 = np.asarray(s.obs)
        p = _privileged(env, s)
        np.testing.assert_array_equal(np.asarray(s.obs), obs0)  # the observation is unchanged
        actions = ([0.5, -0.3, 0.2, 1.0], [-0.4, 0.6, 0.1, -1.0], [0.2, 0.2, -0.6, 0.0])
        for i, a in enumerate(actions):
            s = step(s, jnp.array(a))
            t, p = s.pipeline_state.task, _privileged(env, s)
            k = int(t.stage)
            assert k == 0
            d = envs.DOMAINS.index(domain)
            used, budget = int(t.stage_step), int(t.stage_budget)
            np.testing.assert_allclose(p["stage_time_used"], used / budget, rtol=1e-6)
            np.testing.assert_allclose(p["stage_time_left"], (budget - used) * cfg.dt, rtol=1e-6)
            assert p["speed_breach"][0] == float(t.speed_breach) == 0.0
            assert p["speed_checked"][0] == float(int(t.stage_step) >= cfg.speed_grace_steps)
            np.testing.assert_allclose(p["speed_limit"], float(dom.speed_cap(dcfg, omegas[k]))
                                       * (1 + cfg.speed_tolerance), rtol=1e-6)
            np.testing.assert_allclose(p["energy_used"], float(t.stage_energy)
                                       / float(dom.energy_capacity(dcfg, omegas[k])), rtol=1e-5)
            np.testing.assert_array_equal(p["drive"], np.asarray(t.drive))
            np.testing.assert_allclose(p["stage_omega"], omegas[k] / 8)
            np.testing.assert_allclose(p["episode_time"], (i + 1) / cfg.episode_length, rtol=1e-6)
            np.testing.assert_array_equal(p["stage"], np.eye(5)[k])
            np.testing.assert_array_equal(p["domain"], np.eye(3)[d])
            np.testing.assert_array_equal(p["sequence"], np.eye(4)[[1, 0, 2, 3]].reshape(-1))
            np.testing.assert_allclose(p["omega"], omegas / 8)
            np.testing.assert_array_equal(p["completed"], 0.0)
            data = s.pipeline_state.data
            np.testing.assert_allclose(p["hand_target_offset"], np.asarray(
                data.mocap_pos[env._ids.mocap_hand] - data.site_xpos[env._ids.tcp_site]), atol=1e-7)
            assert p["nonfinite"][0] == 0.0
        assert (p["energy_used"][0] > 0) and (p["drive"] != 0).any()
        # the wind force field is the force the next step applies
        s_next = step(s, ZERO)
        np.testing.assert_allclose(p["wind_force"] * dcfg.wind_force,
                                   float(s_next.metrics["wind_force"]), rtol=1e-6, atol=1e-7)
        assert (p["wind_force"][0] != 0) == (domain == "wind")
        # the drawer closed: stage 0 completes and stage 1 (the puck, omega 6) begins
        s = step(_set_qpos(env, s, "drawer_slide", 0.0), ZERO)
        t, p = s.pipeline_state.task, _privileged(env, s)
        assert int(t.stage) == 1 and bool(t.success[0])
        np.testing.assert_array_equal(p["stage"], np.eye(5)[1])
        np.testing.assert_array_equal(p["completed"], np.asarray(t.completed, np.float32))
        assert p["stage_time_used"][0] == 0.0 and p["energy_used"][0] == 0.0
        np.testing.assert_allclose(p["stage_time_left"], int(t.stage_budget) * cfg.dt, rtol=1e-6)
        np.testing.assert_allclose(p["stage_omega"], omegas[1] / 8)


def test_privileged_state_breach_batch_and_end(env, fns):
    """The breach latch shows; a batch of lanes gives each lane's own; once all stages are
    over the time fields are 0 and the stage one-hot says so."""
    _, step = fns
    grace = env.config.speed_grace_steps
    s = _reset(fns, omega=2.0)
    prev = s.pipeline_state.task.prev_frame
    sb = step(_set_task(s, prev_frame=prev.at[0].add(-0.1), stage_step=jnp.int32(grace)), ZERO)
    assert bool(sb.pipeline_state.task.speed_breach)
    p = _privileged(env, sb)
    assert p["speed_breach"][0] == 1.0 and p["speed_checked"][0] == 1.0
    s_end = step(_set_task(s, stage=jnp.int32(3), stage_budget=jnp.int32(1)), ZERO)
    p_end = _privileged(env, s_end)
    np.testing.assert_array_equal(p_end["stage"], np.eye(5)[4])
    assert p_end["stage_time_used"][0] == 0.0 and p_end["stage_time_left"][0] == 0.0
    # batched: (2, P), each row the lane's own (a State or its pipeline state)
    both = jax.tree.map(lambda x, y: jnp.stack([x, y]), sb, s_end)
    pb = np.asarray(env.privileged_state(both))
    assert pb.shape == (2, envs.PRIVILEGED_SIZE)
    np.testing.assert_array_equal(pb[0], np.asarray(env.privileged_state(sb)))
    np.testing.assert_array_equal(pb[1], np.asarray(env.privileged_state(s_end.pipeline_state)))
    with pytest.raises(TypeError, match="privileged_state takes a State"):
        env.privileged_state(s.obs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(sequence="puck-drawer-button-fridge"), "unknown sub-task 'fridge'"),
    (dict(sequence="puck-drawer-button-puck"), "repeats sub-task"),
    (dict(sequence="puck-drawer-button"), "has 3 sub-tasks"),
    (dict(domain="gravity"), "unknown domain 'gravity'"),
    (dict(omega=8.5), r"omega 8.5 is outside the range \[0, 8\]"),
    (dict(omega=-1.0), r"omega -1 is outside the range \[0, 8\]"),
    (dict(omega=-1), r"omega -1 is outside the range \[0, 8\]"),
    (dict(omega="-1"), r"omega -1 is outside the range \[0, 8\]"),  # the CLI's --omega -1
    (dict(omega="2-6--1-6"), r"omega -1 in '2-6--1-6' is outside the range \[0, 8\]"),
    (dict(omega=[1.0, 2.0, 3.0]), "has 3 values"),
    (dict(omega="2-6-x-6"), "'2-6-x-6' is not a number"),
    (dict(omega=float("nan")), "outside"),
])
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        envs.make(**kwargs)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kwargs, match", [
    (dict(sequence=None), "sequence must be a string .* got None"),
    (dict(sequence=7), "sequence must be a string .* got 7"),
    (dict(config="x"), "config must be an envs.EnvConfig .* got 'x'"),
    (dict(omega=True), "omega must be a number .* got True"),
    (dict(omega=[1.0, False, 2.0, 3.0]), "omega must be a number .* got \\[1.0, False"),
    (dict(omega=None), "omega must be a number .* got None"),
])
def test_bad_input_type_raises(kwargs, match):
    """A value of the wrong kind is a one-line TypeError naming it, never taken as another
    (True is no omega of 1)."""
    with pytest.raises(TypeError, match=match) as e:
        envs.make(**kwargs)
    assert "\n" not in str(e.value)
    with pytest.raises(TypeError, match="params must be an envs.EnvParams"):
        envs.MultiStageEnv(params="puck-drawer-button-door")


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
