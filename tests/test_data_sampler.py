"""The skill-window sampler on synthetic device data (CPU, no MJX)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from duskill_mjx import data
from experts import dataset_format as df
from experts import manifest as mf

LENGTHS = (3, 10, 1, 7, 0)
H = 5


def make_traj(lengths) -> df.Trajectories:
    """Self-consistent trajectories with obs[i, t, :2] = actions[i, t, :2] = (i, t)."""
    lengths = np.asarray(lengths, np.int32)
    n, t_max = len(lengths), int(lengths.max())
    seq = np.asarray([2, 0, 3, 1], np.int8)
    om = np.asarray([2.0, 0.0, 6.0, 8.0], np.float32)
    t = np.arange(t_max)
    valid = t[None, :] < lengths[:, None]
    stage = np.where(valid, np.minimum(4 * t[None, :] // np.maximum(lengths[:, None], 1), 3), 4)
    obs = np.zeros((n, t_max + 1, envs.OBS_SIZE), np.float32)
    obs[:, :, 0] = np.arange(n)[:, None]
    obs[:, :, 1] = np.arange(t_max + 1)[None, :]
    obs[np.arange(t_max + 1)[None, :] > lengths[:, None]] = -1.0
    actions = np.zeros((n, t_max, envs.ACTION_SIZE), np.float32)
    actions[:, :, 0] = np.arange(n)[:, None]
    actions[:, :, 1] = t[None, :]
    actions[~valid] = -1.0
    return df.Trajectories(
        observations=obs, actions=actions, rewards=np.zeros((n, t_max), np.float32),
        valid=valid, stage=stage.astype(np.int8),
        subtask=np.where(stage < 4, seq[np.minimum(stage, 3)], -1).astype(np.int8),
        omega=np.where(valid, om[np.minimum(stage, 3)], 0.0).astype(np.float32),
        lengths=lengths, sequence=np.tile(seq, (n, 1)), config_omega=np.tile(om, (n, 1)),
        domain=np.zeros(n, np.int8), seeds=np.arange(n, dtype=np.uint32),
        stages_completed=np.full(n, 4, np.int8),
    ).validate()


def write_train_root(root: str, sets: dict) -> None:
    """A dataset root holding ``sets`` ({(domain, level): Trajectories}) as training sets,
    each listed in the manifest under its first trajectory's configuration."""
    import os

    from experts.suite import TaskConfig

    entries = []
    for (domain, level), traj in sets.items():
        rel = mf.dataset_path(domain, level, "train")
        digest = df.save_npz(os.path.join(root, rel), traj)
        config = TaskConfig("-".join(envs.SUBTASKS[i] for i in traj.sequence[0]),
                            tuple(map(float, traj.config_omega[0])))
        n = traj.num_trajectories
        entries.append(mf.dataset_entry(rel, domain, level, "train", [config], traj, digest,
                                        requested=n, attempts=n, failed=0, success_rate=1.0))
    mf.write_manifest(root, mf.new_manifest({"tool": "test"}, entries))


@pytest.fixture(scope="module")
def dataset():
    return data.to_device(make_traj(LENGTHS))


def test_to_device_dtypes(dataset):
    assert dataset.observations.shape == (5, 11, 80) and dataset.observations.dtype == jnp.float32
    assert dataset.subtask.dtype == jnp.int32 and dataset.stage.dtype == jnp.int32
    assert dataset.valid.dtype == jnp.bool_ and dataset.lengths.dtype == jnp.int32
    # the spec a table compiles its evaluation for before loading anything to the device
    spec = data.device_dataset_spec(make_traj(LENGTHS))
    assert jax.tree.map(lambda x: (x.shape, x.dtype), spec) == jax.tree.map(
        lambda x: (x.shape, x.dtype), dataset)


def test_shapes_and_windows_inside_episodes(dataset):
    sample = jax.jit(data.make_window_sampler(dataset, H, 4096))
    w = sample(jax.random.PRNGKey(0))
    assert w.obs.shape == (4096, H, 80) and w.actions.shape == (4096, H, 4)
    assert w.omega.shape == w.subtask.shape == (4096, H)
    assert w.traj.shape == w.start.shape == (4096,)
    traj, start = np.asarray(w.traj), np.asarray(w.start)
    lengths = np.asarray(LENGTHS)
    assert (start >= 0).all() and (start + H <= lengths[traj]).all()
    steps = start[:, None] + np.arange(H)
    np.testing.assert_array_equal(np.asarray(dataset.valid)[traj[:, None], steps], True)
    # Gathered values are exactly those of (traj, start + k).
    np.testing.assert_array_equal(np.asarray(w.obs[..., 0]), np.broadcast_to(traj[:, None], steps.shape))
    np.testing.assert_array_equal(np.asarray(w.obs[..., 1]), steps)
    np.testing.assert_array_equal(np.asarray(w.actions[..., :2]), np.stack(
        [np.broadcast_to(traj[:, None], steps.shape), steps], -1))
    np.testing.assert_array_equal(np.asarray(w.subtask), np.asarray(dataset.subtask)[traj[:, None], steps])
    np.testing.assert_array_equal(np.asarray(w.omega), np.asarray(dataset.omega)[traj[:, None], steps])
    # The episode states: the window's own episode, steps uniform over [0, length].
    ep = np.asarray(w.episode_step)
    assert ep.shape == (4096, data.EPISODE_STATES) and w.episode_obs.shape == ep.shape + (80,)
    assert (ep >= 0).all() and (ep <= lengths[traj][:, None]).all()
    np.testing.assert_array_equal(np.asarray(w.episode_obs[..., 0]),
                                  np.broadcast_to(traj[:, None], ep.shape))
    np.testing.assert_array_equal(np.asarray(w.episode_obs[..., 1]), ep)
    for i in (1, 3):  # each step of 0..length about equally often
        counts = np.bincount(ep[traj == i].ravel(), minlength=LENGTHS[i] + 1)
        assert counts.size == LENGTHS[i] + 1 and counts.min() > 0.7 * counts.mean()


def test_short_trajectories_never_drawn_and_windows_uniform(dataset):
    sample = jax.jit(data.make_window_sampler(dataset, H, 8192))
    w = sample(jax.random.PRNGKey(1))
    traj, start = np.asarray(w.traj), np.asarray(w.start)
    assert set(np.unique(traj)) == {1, 3}  # lengths 3, 1 and 0 have no 5-step window
    # 6 windows in trajectory 1, 3 in trajectory 3: each of the 9 windows equally likely.
    assert abs((traj == 1).mean() - 6 / 9) < 0.03
    assert set(np.unique(start[traj == 1])) == set(range(6))
    assert set(np.unique(start[traj == 3])) == set(range(3))


def test_deterministic_per_key_and_same_under_jit(dataset):
    sample = data.make_window_sampler(dataset, H, 64)
    jitted = jax.jit(sample)
    a, b = sample(jax.random.PRNGKey(3)), jitted(jax.random.PRNGKey(3))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = jitted(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(b.obs), np.asarray(c.obs))
    d = jitted(jax.random.PRNGKey(4))
    assert not np.array_equal(np.asarray(b.start), np.asarray(d.start)) or not np.array_equal(
        np.asarray(b.traj), np.asarray(d.traj))


def test_a_stacked_dataset_draws_the_windows_it_draws_alone(dataset):
    """Padding a dataset to a larger stack's N and T (trajectories of no windows) changes
    none of its draws: a vmapped pretraining run samples as it would alone."""
    bigger = data.to_device(make_traj((9, 2, 6, 8, 10, 4, 7)))
    stack = data.stack_datasets([dataset, bigger], H)
    for index, alone in ((0, dataset), (1, bigger)):
        a = jax.jit(data.make_window_sampler(alone, H, 256))(jax.random.PRNGKey(6))
        b = jax.jit(lambda k, i=index: stack.sample(jnp.int32(i), k, 256))(jax.random.PRNGKey(6))
        np.testing.assert_array_equal(np.asarray(a.traj), np.asarray(b.traj))
        np.testing.assert_array_equal(np.asarray(a.start), np.asarray(b.start))
        np.testing.assert_array_equal(np.asarray(a.actions), np.asarray(b.actions))


def test_stack_datasets_pads_every_set_as_to_device_then_padding_would():
    """stack_datasets builds its stack on the host in one copy per field; its arrays equal
    what each set gives through to_device, padded on its own to the stack's N and T
    (zeros, sub-task -1), for Trajectories and DeviceDatasets of different N and T alike;
    and a set with no window is refused by its index."""
    import dataclasses

    sets = [make_traj((12, 9, 14)), make_traj((5, 20, 7, 11, 16)),
            data.to_device(make_traj((4, 6)))]
    got = data.stack_datasets(sets, 3)
    n, t = 5, 20
    for f in dataclasses.fields(data.DeviceDataset):
        rows = []
        for part in sets:
            x = np.asarray(getattr(part if isinstance(part, data.DeviceDataset)
                                   else data.to_device(part), f.name))
            widths = [(0, n - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
            if x.ndim >= 2:
                widths[1] = (0, t + (f.name == "observations") - x.shape[1])
            rows.append(np.pad(x, widths, constant_values=-1 if f.name == "subtask" else 0))
        want, have = np.stack(rows), getattr(got.data, f.name)
        assert have.dtype == want.dtype and have.shape == want.shape, f.name
        np.testing.assert_array_equal(np.asarray(have), want, err_msg=f.name)
    # each set's window total: (12-2)+(9-2)+(14-2), (5-2)+(20-2)+(7-2)+(11-2)+(16-2), 2+4
    np.testing.assert_array_equal(np.asarray(got.offsets)[:, -1], [29, 49, 6])
    with pytest.raises(ValueError, match="dataset 1 has no window of horizon=3"):
        data.stack_datasets([sets[0], make_traj((2, 1))], 3)


def test_horizon_one_covers_every_valid_step(dataset):
    w = jax.jit(data.make_window_sampler(dataset, 1, 4096))(jax.random.PRNGKey(5))
    pairs = set(zip(np.asarray(w.traj).tolist(), np.asarray(w.start).tolist()))
    assert pairs == {(i, t) for i, n in enumerate(LENGTHS) for t in range(n)}


@pytest.mark.parametrize("horizon, batch, match", [
    (0, 8, "horizon must be an int >= 1, got 0"),
    (2, 0, "batch_size must be an int >= 1, got 0"),
    (11, 8, r"no trajectory has at least horizon=11 valid steps \(N=5, longest episode 10 steps\)"),
])
def test_construction_errors(dataset, horizon, batch, match):
    with pytest.raises(ValueError, match=match):
        data.make_window_sampler(dataset, horizon, batch)
