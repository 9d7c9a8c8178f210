"""The on-device circular replay buffer (duskill_mjx/replay.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duskill_mjx import replay


def _sample(buf, key, n):
    """n single rows (windows of one row)."""
    return jax.tree.map(lambda x: x[:, 0], replay.sample_windows(buf, key, n, 1, 1)[0])


def test_replay_inserts_wrap_and_sampling_sees_only_written_rows():
    buf = replay.init(5, {"x": jnp.zeros(()), "v": jnp.zeros((2,))})
    rows = lambda a: {"x": jnp.asarray(a, jnp.float32),
                      "v": jnp.stack([jnp.asarray(a, jnp.float32)] * 2, -1)}
    buf = replay.insert(buf, rows([1, 2, 3]))
    assert int(buf.size) == 3 and int(buf.insert) == 3
    got = _sample(buf, jax.random.PRNGKey(0), 500)
    assert set(np.asarray(got["x"]).tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(got["v"][:, 0], got["x"])  # rows stay together
    buf = replay.insert(buf, rows([4, 5, 6, 7]))  # wraps: 6 and 7 overwrite 1 and 2
    np.testing.assert_array_equal(buf.data["x"], [6, 7, 3, 4, 5])
    assert int(buf.size) == 5 and int(buf.insert) == 2
    got = set(np.asarray(_sample(buf, jax.random.PRNGKey(1), 500)["x"]).tolist())
    assert got == {3.0, 4.0, 5.0, 6.0, 7.0}
    with pytest.raises(ValueError, match="capacity 5"):
        replay.insert(buf, rows(np.arange(6)))
    with pytest.raises(ValueError, match="capacity"):
        replay.init(0, {"x": jnp.zeros(())})


def test_sample_windows_follow_one_env_and_know_their_written_rows():
    """With 2 rows per insert (two envs), a window is one env's consecutive rows: x = 10 *
    iteration + env. Rows not yet written, and rows overwritten after the buffer wrapped,
    are not valid; column 0 is what single rows draw with the same key."""
    E = 2
    buf = replay.init(7, {"x": jnp.zeros(())})
    for it in range(3):  # iterations 0..2: rows 0, 1, 10, 11, 20, 21
        buf = replay.insert(buf, {"x": jnp.asarray([10.0 * it, 10.0 * it + 1])})
    key = jax.random.PRNGKey(0)
    rows, valid = replay.sample_windows(buf, key, 200, 3, E)
    x, valid = np.asarray(rows["x"]), np.asarray(valid)
    np.testing.assert_array_equal(x[:, 0], _sample(buf, key, 200)["x"])
    it0 = x[:, 0] // 10
    for k in range(3):
        np.testing.assert_array_equal(valid[:, k], it0 + k <= 2)
        np.testing.assert_array_equal(x[valid[:, k], k], x[valid[:, k], 0] + 10 * k)
    buf = replay.insert(buf, {"x": jnp.asarray([30.0, 31.0])})  # wraps: 31 overwrites 0
    rows, valid = replay.sample_windows(buf, jax.random.PRNGKey(1), 300, 3, E)
    x, valid = np.asarray(rows["x"]), np.asarray(valid)
    assert set(x[:, 0].tolist()) == {1.0, 10.0, 11.0, 20.0, 21.0, 30.0, 31.0}
    it0 = x[:, 0] // 10
    for k in range(3):
        np.testing.assert_array_equal(valid[:, k], it0 + k <= 3)
        np.testing.assert_array_equal(x[valid[:, k], k], x[valid[:, k], 0] + 10 * k)


# ---- distributions -------------------------------------------------------------------------
