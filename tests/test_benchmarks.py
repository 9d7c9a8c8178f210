"""The benchmark scripts' output folder: a rerun into a folder holding a published record
stops, naming the file, before any work, unless --overwrite is given."""

import argparse
import os
import shutil
import subprocess
import sys

import pytest

_BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      "benchmarks")
sys.path.insert(0, _BENCH)
import report  # noqa: E402  (benchmarks/report.py; the scripts import it the same way)


def _parser(default=None):
    p = argparse.ArgumentParser(prog="bench")
    report.add_out_arguments(p, default=default)
    return p


def test_refuse_overwrite_names_the_file(tmp_path, capsys):
    (tmp_path / "b.json").write_text("{}")
    p = _parser()
    args = p.parse_args(["--out", str(tmp_path)])
    report.refuse_overwrite(p, args, "a.json")  # absent: no error
    with pytest.raises(SystemExit) as e:
        report.refuse_overwrite(p, args, "a.json", "b.json")
    assert e.value.code == 2
    assert f"{tmp_path / 'b.json'} exists; pass --overwrite" in capsys.readouterr().err
    report.refuse_overwrite(p, p.parse_args(["--out", str(tmp_path), "--overwrite"]),
                            "b.json")
    with pytest.raises(SystemExit):  # another folder than --out, as datasets.py's --keep
        report.refuse_overwrite(p, _parser().parse_args(["--out", "/nonexistent"]),
                                "b.json", folder=str(tmp_path))


def test_out_is_required_without_a_default(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args([])
    assert _parser(default="somewhere").parse_args([]).out == "somewhere"


def test_script_stops_before_its_run(tmp_path):
    """expert_acceptance.py would compile and roll out the expert for minutes on a CPU:
    the refusal comes first."""
    (tmp_path / "expert_acceptance.md").write_text("published\n")
    proc = subprocess.run([sys.executable, os.path.join(_BENCH, "expert_acceptance.py"),
                           "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "expert_acceptance.md exists" in proc.stderr
    assert (tmp_path / "expert_acceptance.md").read_text() == "published\n"


def _git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


def _tarball(path, files):
    """A gpu_session.sh-like tarball: ``files`` maps paths under r/ to their text."""
    import io
    import tarfile

    with tarfile.open(path, "w:gz") as t:
        for name, text in files.items():
            data = text.encode()
            info = tarfile.TarInfo(f"r/{name}")
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
        empty = tarfile.TarInfo("r/t2")  # a step that did not run leaves an empty folder
        empty.type = tarfile.DIRTYPE
        t.addfile(empty)


def test_keep_call_files_each_run_of_a_call_and_refuses_other_code(tmp_path, monkeypatch,
                                                                   capsys):
    """keep_call.py puts every run's tarball of one call into its own callK folder under
    <card>_<the code's last commit>, commits them when asked, and refuses records of other
    code (by their source digest), a call kept already, or a dirty checkout before writing
    anything."""
    import json

    import keep_call
    from train.tables import source_digest

    for k in ("AUTHOR", "COMMITTER"):  # a CI clone may have no git identity
        monkeypatch.setenv(f"GIT_{k}_NAME", "test")
        monkeypatch.setenv(f"GIT_{k}_EMAIL", "test@example.com")
    repo = tmp_path / "repo"
    (repo / "train").mkdir(parents=True)
    (repo / "train" / "x.py").write_text("x = 1\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "code")
    code, digest = _git(repo, "rev-parse", "--short", "HEAD"), source_digest(str(repo))
    (repo / "README.md").write_text("notes\n")  # a commit that leaves the code as it was
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "notes")
    cell = json.dumps(dict(mean=3.5, source=digest))
    card = "NVIDIA H100 80GB HBM3, 81559 MiB\nabc1234 lagging commit\n"
    call = tmp_path / "files"
    call.mkdir()
    _tarball(call / "results.1.tgz", {"card.txt": card, "steps.txt": "t1 rc=0 300s\n",
                                      "t1/cells/bc/speed_source.json": cell})
    _tarball(call / "partial.tgz", {"card.txt": card, "steps.txt": "suite rc=0 79s\n"})
    (call / "jaxcache_h100.tgz").write_bytes(b"cache")

    written = keep_call.main([str(call), "--checkout", str(repo), "--commit"])
    base = f"benchmarks/results/h100_{code}"
    assert written == [f"{base}/call1", f"{base}/call2"]
    assert json.loads((repo / base / "call1/t1/cells/bc/speed_source.json").read_text()) == {
        "mean": 3.5, "source": digest}
    assert (repo / base / "call2/steps.txt").read_text() == "suite rc=0 79s\n"
    assert not (repo / base / "call1/t2").exists()  # empty folders pruned
    assert (repo / ".jaxcache/h100.tgz").read_bytes() == b"cache"
    assert _git(repo, "status", "--porcelain", "--", "benchmarks") == ""  # committed
    assert _git(repo, "log", "-1", "--format=%s").startswith("GPU call results kept")

    with pytest.raises(SystemExit):  # the same files again: kept already, not twice
        keep_call.main([str(call), "--checkout", str(repo)])
    assert f"results.1.tgz is kept already, as {base}/call1" in capsys.readouterr().err
    assert not (repo / base / "call3").exists()

    # A later call on the warm machine brings back call1's t1/ again: kept once.
    later = tmp_path / "later"
    later.mkdir()
    _tarball(later / "results.tgz", {"card.txt": card, "steps.txt": "t2 rc=0 200s\n",
                                     "t1/cells/bc/speed_source.json": cell,
                                     "t2/table2.md": "| table |\n"})
    assert keep_call.main([str(later), "--checkout", str(repo)]) == [f"{base}/call3"]
    assert not (repo / base / "call3/t1").exists()
    assert (repo / base / "call3/t2/table2.md").read_text() == "| table |\n"
    assert (repo / base / "call3/carried.txt").read_text() == (
        "t1/: the same files as call1/t1/\n")
    with pytest.raises(SystemExit):  # and it too is known once kept
        keep_call.main([str(later), "--checkout", str(repo)])
    assert f"results.tgz is kept already, as {base}/call3" in capsys.readouterr().err
    shutil.rmtree(repo / base / "call3")

    # Records of other code are refused.
    other = tmp_path / "other"
    other.mkdir()
    _tarball(other / "results.tgz", {"card.txt": card, "steps.txt": "",
                                     "t1/cells/bc/speed_level1.json":
                                         json.dumps(dict(source="0123456789ab"))})
    with pytest.raises(SystemExit):
        keep_call.main([str(other), "--checkout", str(repo)])
    assert f"source digest ['0123456789ab'] is not this checkout's {digest}" in (
        capsys.readouterr().err)
    assert not (repo / base / "call3").exists()
    (repo / "train" / "x.py").write_text("x = 2\n")  # dirty: which commit ran is unknown
    with pytest.raises(SystemExit):
        keep_call.main([str(call), "--checkout", str(repo)])
    assert "uncommitted changes" in capsys.readouterr().err
    assert not (repo / base / "call3").exists()


def test_sampler_steps_pairs_cells_by_target_and_refuses_other_models(tmp_path):
    """sampler_steps.py compares table runs cell by cell, the change being the mean of the
    per-target changes with its standard error over targets; a run whose cell came from
    other pretrained models (or any other setting but the sampler) is refused."""
    import json

    import sampler_steps

    def run(name, steps, per_target, identity="models-a"):
        from train.tables import CELL_FORMAT

        cell = dict(format=CELL_FORMAT, key="duskill", method="DuSkill", domain="speed",
                    level="level3",
                    mean=sum(per_target.values()) / len(per_target), per_target=per_target,
                    config={"sample_steps": steps}, pretrain_identity=identity,
                    episodes_per_target_and_seed=5, max_steps=None, fewshot={}, fewshot_data={},
                    seeds=1, outcomes={"over_constraint": 0.1, "timed_out": 0.2},
                    wall_s={"evaluate": 10.0}, commit="abc", source="def", device="cpu")
        folder = tmp_path / name / "cells" / "duskill"
        folder.mkdir(parents=True)
        (folder / "speed_level3.json").write_text(json.dumps(cell))
        return str(tmp_path / name)

    full = run("full", None, {"a": 4.0, "b": 3.0, "c": 2.0})
    ddim = run("ddim", 10, {"a": 3.0, "b": 3.0, "c": 2.5})
    rows = sampler_steps.compare([full, ddim])["rows"]
    assert [r["sample_steps"] for r in rows] == [None, 10]
    assert rows[0]["change"] == 0.0
    assert abs(rows[1]["change"] - (-1.0 + 0.0 + 0.5) / 3) < 1e-12
    # diffs -1, 0, 0.5 around their mean -1/6: sample std / sqrt(3)
    d = [-1.0, 0.0, 0.5]
    m = sum(d) / 3
    assert abs(rows[1]["change_se"] - (sum((x - m) ** 2 for x in d) / 2 / 3) ** 0.5) < 1e-12
    other = run("other", 5, {"a": 4.0, "b": 3.0, "c": 2.0}, identity="models-b")
    with pytest.raises(ValueError, match="differs from the reference's in \\['pretrain_identity"):
        sampler_steps.compare([full, other])
    with pytest.raises(ValueError, match="holds no cells"):
        sampler_steps.compare([str(tmp_path / "empty")])
    out = tmp_path / "out"
    assert sampler_steps.main([full, ddim, "--out", str(out)]) == 0
    assert "| DuSkill | speed | level3 | DDIM 10 | 2.83 | -0.17 (0.44) |" in (
        out / "sampler_steps.md").read_text()
    with pytest.raises(SystemExit):  # published: refused without --overwrite
        sampler_steps.main([full, ddim, "--out", str(out)])


def test_sequence_position_takes_each_configurations_own_first_trajectories():
    """sequence_position.py's demonstrations for a training sequence are the first k
    trajectories of that sequence at those omegas, and too few of them is an error."""
    import numpy as np

    import envs
    import sequence_position
    from experts.suite import TaskConfig
    from test_data_sampler import make_traj

    traj = make_traj((5, 6, 7, 8, 9))  # sequence 2-0-3-1, omegas 2-0-6-8 in every row
    traj.sequence[[1, 3]] = [0, 1, 2, 3]  # rows 1 and 3: another sequence
    traj.config_omega[4] = [2.0, 0.0, 6.0, 6.0]  # row 4: the same sequence, other omegas
    name = "-".join(envs.SUBTASKS[i] for i in (2, 0, 3, 1))
    config = TaskConfig(name, (2.0, 0.0, 6.0, 8.0))
    got = sequence_position._config_trajectories(traj, config, 2)
    np.testing.assert_array_equal(got.lengths, [5, 7])  # rows 0 and 2
    with pytest.raises(ValueError, match="holds 2 trajectories of .*, fewer than 3"):
        sequence_position._config_trajectories(traj, config, 3)


def test_pretrain_setup_times_every_part_of_a_two_cell_setup(tmp_path):
    """pretrain_setup.py times every part of a two-cell setup (BC, one seed, sets of
    different N and T) into its record. (stack_datasets' arrays are checked in
    test_data_sampler.)"""
    import json

    import envs
    from test_data_sampler import make_traj, write_train_root

    sets = {"source": make_traj((12, 9, 14)), "level1": make_traj((5, 20, 7, 11, 16))}
    root = str(tmp_path / "data")
    write_train_root(root, {("speed", level): traj for level, traj in sets.items()})
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, os.path.join(_BENCH, "pretrain_setup.py"),
                           "--data", root, "--method", "bc", "--domains", "speed",
                           "--levels", "source", "level1", "--seeds", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    record = json.loads((out / "pretrain_setup.json").read_text())
    assert record["runs"] == 2 and record["stacked_shape"] == [2, 5, 21, envs.OBS_SIZE]
    for part in ("load_s", "stack_s", "stack_again_s", "make_s", "init_compile_s",
                 "init_run_s"):
        assert record[part] >= 0, part
    assert "| init_compile |" in (out / "pretrain_setup.md").read_text()


def test_critic_check_rebuilds_episodes_and_their_returns_from_interleaved_rows():
    """critic_check.py's episode_returns finds each lane's episodes in rows laid out
    iteration-major (an episode ends where the next row of the lane does not continue it,
    or at a terminal row), sums their discounted rewards, and leaves the lane's still-open
    last episode out; awac_gain is positive where the weights favour high returns and
    negative where they favour low ones."""
    import numpy as np

    import critic_check

    # 2 lanes x 5 iterations; lane 0: an episode of 3 rows (ended by a reset), then 2
    # open rows; lane 1: a terminal episode of 2 rows, then one of 3 ending at a reset
    # that the buffer does not show (still open)
    s = 4
    obs = np.zeros((5, 2, s))
    nxt = np.zeros((5, 2, s))
    obs[:, 0, 0] = [1, 2, 3, 10, 11]
    nxt[:, 0, 0] = [2, 3, 99, 11, 12]  # row 2: its next state is not row 3's (a reset)
    obs[:, 1, 0] = [5, 6, 20, 21, 22]
    nxt[:, 1, 0] = [6, 7, 21, 22, 23]  # row 1 is terminal (7 is not row 2's 20 either)
    reward = np.asarray([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    terminal = np.zeros((5, 2))
    terminal[1, 1] = 1.0
    g, complete, end, cont = critic_check.episode_returns(
        obs.reshape(10, s), nxt.reshape(10, s), reward.reshape(10), terminal.reshape(10),
        lanes=2, discount=0.5)
    g, complete, end = g.reshape(5, 2), complete.reshape(5, 2), end.reshape(5, 2)
    np.testing.assert_array_equal(end[:, 0], [False, False, True, False, False])
    np.testing.assert_array_equal(end[:, 1], [False, True, False, False, False])
    np.testing.assert_array_equal(complete[:, 0], [True, True, True, False, False])
    np.testing.assert_array_equal(complete[:, 1], [True, True, False, False, False])
    np.testing.assert_allclose(g[:3, 0], [1 + 0.5 * 0 + 0.25 * 1, 0 + 0.5 * 1, 1])
    np.testing.assert_allclose(g[:2, 1], [0 + 0.5 * 1, 1])
    assert cont == 6 / 8  # lane 0 breaks once, lane 1 once, of 4 joins each
    with pytest.raises(ValueError, match="not a whole number of iterations"):
        critic_check.episode_returns(obs.reshape(10, s)[:9], nxt.reshape(10, s)[:9],
                                     reward.reshape(10)[:9], terminal.reshape(10)[:9],
                                     lanes=2, discount=0.5)
    rng = np.random.default_rng(0)
    returns = rng.normal(size=500)
    up = critic_check.awac_gain(returns, returns, 0.1, 64, 200, rng)[0]
    down = critic_check.awac_gain(returns, -returns, 0.1, 64, 200, rng)[0]
    assert up > 0.5 and down < -0.5
    assert np.isnan(critic_check.awac_gain(returns, returns, 0.0, 64, 200, rng)[0])
    assert critic_check.spearman(np.arange(5.0), np.arange(5.0) ** 3) == pytest.approx(1.0)
    assert critic_check.spearman(np.arange(5.0), -np.arange(5.0)) == pytest.approx(-1.0)
    # ties share their mean rank: ranks of (0, 0, 1) are (0.5, 0.5, 2)
    assert critic_check.spearman([0.0, 0.0, 1.0], [1.0, 2.0, 3.0]) == pytest.approx(
        np.corrcoef([0.5, 0.5, 2.0], [0.0, 1.0, 2.0])[0, 1])
    assert np.isnan(critic_check.spearman([0.0, 0.0], [1.0, 2.0]))
    # a full buffer that wrapped is read oldest first; one still filling as it is
    import types

    import jax.numpy as jnp
    from duskill_mjx.replay import ReplayState
    from duskill_mjx.sac import Transition

    col = jnp.arange(6.0)[None, :, None]  # one run, capacity 6
    data = Transition(obs=col, action=col, reward=col[..., 0], terminal=col[..., 0],
                      next_obs=col)
    full = types.SimpleNamespace(replay=ReplayState(data=data, insert=jnp.asarray([2]),
                                                    size=jnp.asarray([6])))
    np.testing.assert_array_equal(critic_check.run_rows(full, 0)["reward"], [2, 3, 4, 5, 0, 1])
    part = types.SimpleNamespace(replay=ReplayState(data=data, insert=jnp.asarray([4]),
                                                    size=jnp.asarray([4])))
    np.testing.assert_array_equal(critic_check.run_rows(part, 0)["reward"], [0, 1, 2, 3])


def test_critic_check_reads_a_finished_online_run_and_leaves_its_folder_as_it_was(tmp_path):
    """critic_check.py refuses a run that has not finished, then loads the finished one
    (a tiny CPU run: 2 lanes, 40-step episodes of 4 decisions, 20 iterations) from a copy
    of its folder: 40 rows per run, of which the 8 episodes that ended hold 32 (each
    lane's last is still open), and the run's own files are untouched."""
    import json

    data, run, out = tmp_path / "data", tmp_path / "run", tmp_path / "check"

    def call(*argv, check=True):
        proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0 or not check, proc.stderr[-2000:]
        return proc

    call("-m", "train.cli", "datasets", "--domains", "speed", "--levels", "level3",
         "--train-per-config", "1", "--fewshot-per-config", "1", "--spare-per-config", "0",
         "--out", str(data))
    args = ["--data", str(data), "--out", str(run), "--tiny", "--seeds", "2", "--sac-preset",
            "awac", "--env-steps", "400", "--chunk-env-steps", "200"]
    script = os.path.join(_BENCH, "critic_check.py")
    proc = call(script, *args, "--check-out", str(out), check=False)
    assert proc.returncode == 2 and "result.json does not exist" in proc.stderr
    call("-m", "train.cli", "online", *args)

    def files():
        return {os.path.relpath(os.path.join(d, p), run): (os.path.getsize(os.path.join(d, p)),
                                                            os.path.getmtime(os.path.join(d, p)))
                for d, _, fs in os.walk(run) for p in fs}

    before = files()
    call(script, *args, "--check-out", str(out))
    assert files() == before
    record = json.loads((out / "critic_check.json").read_text())
    assert [r["seed"] for r in record["runs"]] == [0, 1]
    for r in record["runs"]:
        assert (r["rows"], r["complete_rows"], r["episodes"]) == (40, 32, 8), r
        assert r["continuity"] == pytest.approx(30 / 38)  # 2 lanes x 19 joins, 8 resets
        assert r["awac_beta"] == pytest.approx(0.1)
