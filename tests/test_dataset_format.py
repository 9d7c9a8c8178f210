"""Dataset files: exact round trips, the documented layout and refusal of bad files
(CPU, no MJX)."""

import numpy as np
import pytest
from dataset_helpers import TRAIN, assert_same, make_traj

import envs
from duskill_base.files import sha256_file
from experts import dataset_format as df


def test_file_round_trip_is_exact(tmp_path):
    """A file holds exactly the documented arrays, each trajectory's own steps one after
    another (the module docstring's recipe), no padding stored, and loads back exactly."""
    train = df.concat_trajectories([make_traj([5, 9, 7], TRAIN[0], seed0=0),
                                    make_traj([12, 3], TRAIN[1], seed0=100)])
    path = tmp_path / "train.npz"
    assert df.save_npz(path, train) == sha256_file(path)
    assert_same(df.load_npz(path), train)
    with np.load(path, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(df.FILE_FIELDS)
        assert z["actions"].shape == (train.lengths.sum(), envs.ACTION_SIZE)
        assert int(z["max_steps"]) == 12
        actions = np.split(z["actions"], np.cumsum(z["lengths"])[:-1])
        observations = np.split(z["observations"], np.cumsum(z["lengths"] + 1)[:-1])
    for i, length in enumerate(train.lengths):
        np.testing.assert_array_equal(actions[i], train.actions[i, :length])
        np.testing.assert_array_equal(observations[i], train.observations[i, :length + 1])
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]


def test_padding_is_restored_not_stored(tmp_path):
    """A trajectory padded beyond its longest episode keeps its T; the file holds the
    steps alone (a longer pad writes the same bytes apart from max_steps)."""
    traj = make_traj([4, 6], TRAIN[0])
    wide = df.pad_trajectories(traj, 40)
    df.save_npz(tmp_path / "a.npz", traj)
    df.save_npz(tmp_path / "b.npz", wide)
    assert_same(df.load_npz(tmp_path / "b.npz"), wide)
    assert df.load_npz(tmp_path / "b.npz").max_steps == 40
    assert (tmp_path / "a.npz").stat().st_size == (tmp_path / "b.npz").stat().st_size


@pytest.mark.parametrize("change, match", [
    (lambda z: dict(z, lengths=z["lengths"] - np.int32(1)),
     "observations has 12 rows, expected S\\+N = 10"),
    (lambda z: dict(z, actions=z["actions"][:-1]), "actions has 9 rows, expected S = 10"),
    (lambda z: dict(z, observations=z["observations"][:-1]),
     "observations has 11 rows, expected S\\+N = 12"),
    (lambda z: dict(z, max_steps=np.asarray(5, np.int32)), r"lengths must lie in \[0, max_steps\]"),
    (lambda z: dict(z, stage=z["stage"].astype(np.int32)), "stage has shape .* and dtype int32"),
    (lambda z: {k: v for k, v in z.items() if k != "max_steps"}, r"missing \['max_steps'\]"),
    (lambda z: dict(z, valid=np.ones(3, bool)), r"unexpected \['valid'\] \(a format-1 file"),
])
def test_badly_packed_file_is_refused(tmp_path, change, match):
    path = tmp_path / "a.npz"
    df.save_npz(path, make_traj([4, 6], TRAIN[0]))
    with np.load(path) as z:
        arrays = change(dict(z))
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=f"a.npz does not match the format: .*{match}"):
        df.load_npz(path)


def test_empty_file_is_refused(tmp_path):
    path = tmp_path / "a.npz"
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="a.npz is corrupt or truncated"):
        df.load_npz(path)
    with pytest.raises(FileNotFoundError, match="b.npz does not exist"):
        df.load_npz(tmp_path / "b.npz")


def test_concat_pads_with_documented_values():
    a = make_traj([3], TRAIN[0])
    b = make_traj([6], TRAIN[1])
    c = df.concat_trajectories([a, b]).validate()
    assert c.actions.shape == (2, 6, 4) and c.observations.shape == (2, 7, 80)
    assert not c.valid[0, 3:].any() and (c.stage[0, 3:] == 4).all() and (c.subtask[0, 3:] == -1).all()
    assert (c.observations[0, 4:] == 0).all()
    with pytest.raises(ValueError, match="at least one"):
        df.concat_trajectories([])


def test_existing_file_is_not_overwritten(tmp_path):
    traj = make_traj([4, 2], TRAIN[0])
    path = tmp_path / "a.npz"
    path.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="a.npz"):
        df.save_npz(path, traj)
    assert path.read_bytes() == b"keep"
    digest = df.save_npz(path, traj, overwrite=True)
    assert digest == sha256_file(path)
    assert_same(df.load_npz(path), traj)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


@pytest.mark.parametrize("field, change, match", [
    ("lengths", lambda t: np.asarray([5, 6], np.int32), r"lengths\[0\] = 5 but valid has 4"),
    ("valid", lambda t: np.concatenate([t.valid[:, :1], ~t.valid[:, :1], t.valid[:, 2:]], 1),
     "valid is not a prefix mask"),
    ("actions", lambda t: t.actions.astype(np.float64), "actions has dtype float64"),
    ("observations", lambda t: t.observations[:, :-1], r"observations has shape \(2, 6, 80\)"),
    ("seeds", lambda t: t.seeds[:1], r"seeds has shape \(1,\)"),
    ("subtask", lambda t: np.full_like(t.subtask, 3), "subtask disagrees"),
    ("stage", lambda t: np.full_like(t.stage, 7), r"stage must lie in \[0, 4\]"),
])
def test_validate_names_the_field(field, change, match):
    traj = make_traj([4, 6], TRAIN[0])
    with pytest.raises(ValueError, match=f"Trajectories.{match}"):
        traj.replace(**{field: change(traj)}).validate()
