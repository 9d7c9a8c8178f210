"""Checked checkpoints (train/checkpoints.py) and honest resumes: a pretraining or few-shot
checkpoint with flipped bytes, a truncated file or no ``state/`` fails with one line that
names the file (the library's ValueError, the CLI's ``error:`` line and exit status 1);
a resume of another run (seeds, data, few-shot settings) or one asking for fewer steps
than the checkpoint holds is refused in one line and changes nothing; a save cut off
before its seal resumes from the step before.

The runs are tests/fault_worker.py's (tiny networks on tests/dataset_helpers.py's
synthetic dataset root), the same programs as tests/test_faults.py's.
"""

import hashlib
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import fault_worker
from duskill_mjx.data import to_device
from duskill_mjx.fewshot import FewShotConfig
from experts.manifest import load_dataset
from train.adapt import evaluate_run, fewshot_run
from train.checkpoints import SEAL, Checkpoints, check_finite, restore_tree, save_tree
from train.pretrain import PretrainConfig, load_pretrained, pretrain

HERE = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture(scope="module")
def root(tiny_data_root):
    return tiny_data_root


@pytest.fixture(scope="module")
def run(tiny_pretraining):
    """A finished tiny pretraining run folder (checkpoints of steps 8 and 12) and its state."""
    return tiny_pretraining[:2]


@pytest.fixture(scope="module")
def fewshot(run, root, tmp_path_factory):
    """A finished few-shot folder of ``run``."""
    out = str(tmp_path_factory.mktemp("fs") / "fs")
    fault_worker.fewshot(run[0], root, out)
    return out


def _copy(src: str, dst) -> str:
    shutil.copytree(src, str(dst))
    return str(dst)


def _digests(folder: str) -> dict:
    """sha256 of every file under ``folder`` (to check that nothing changed)."""
    out = {}
    for dirpath, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _largest(folder: str) -> str:
    files = [os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs]
    return max(files, key=os.path.getsize)


def _damage(folder: str, how: str) -> str:
    """Damages the sealed folder's ``state`` (or, for a tree, its arrays); returns the path
    the error must name."""
    state = os.path.join(folder, "state") if os.path.isdir(os.path.join(folder, "state")) \
        else folder
    if how == "delete state/":
        shutil.rmtree(state)
        return state + os.sep
    victim = _largest(os.path.join(state, "ocdbt.process_0")
                      if os.path.isdir(os.path.join(state, "ocdbt.process_0")) else state)
    with open(victim, "r+b") as f:
        data = bytearray(f.read())
        if how == "flip a byte":
            data[len(data) // 2] ^= 0x40
        else:
            data = data[:len(data) // 2]
        f.seek(0)
        f.truncate()
        f.write(bytes(data))
    return victim


def _one_line_error(excinfo, names: str) -> None:
    message = str(excinfo.value)
    assert "\n" not in message, message
    assert names in message, message


def _cli_error(argv, names: str) -> None:
    """``duskill-mjx ARGV`` (in this process) ends in one ``error:`` line naming ``names``."""
    from train.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert isinstance(e.value.code, str), e.value.code  # printed, exit status 1
    assert e.value.code.startswith("error: ") and "\n" not in e.value.code, e.value.code
    assert names in e.value.code, e.value.code


DAMAGE = ["flip a byte", "truncate", "delete state/"]


@pytest.mark.parametrize("how", DAMAGE)
def test_a_damaged_pretraining_checkpoint_fails_in_one_line_naming_the_file(run, root,
                                                                            tmp_path, how):
    folder = _copy(run[0], tmp_path / "run")
    named = _damage(os.path.join(folder, "checkpoints", "12"), how)
    with pytest.raises(ValueError) as e:  # loading it (fewshot, embeddings)
        load_pretrained(folder)
    _one_line_error(e, named)
    with pytest.raises(ValueError) as e:  # resuming it
        fault_worker.pretrain_run(root, folder)
    _one_line_error(e, named)
    out = str(tmp_path / "fs")
    _cli_error(["fewshot", "--checkpoint", folder, "--data", root, "--domain", "speed",
                "--level", "level2", "--target", fault_worker.fewshot_target(),
                "--steps", "4", "--batch-size", "8", "--out", out], named)
    assert not os.path.exists(out) or not os.listdir(out)


def test_the_console_command_exits_with_status_1_and_one_line(run, root, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    named = _damage(os.path.join(folder, "checkpoints", "12"), "flip a byte")
    proc = subprocess.run(
        [sys.executable, "-m", "train.cli", "fewshot", "--checkpoint", folder, "--data", root,
         "--domain", "speed", "--level", "level2", "--target", fault_worker.fewshot_target(),
         "--out", str(tmp_path / "fs")], capture_output=True, text=True,
        cwd=os.path.dirname(HERE))
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error: ") and named in lines[-1], proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_few_shot_policies_fail_in_one_line_before_any_work(fewshot, tmp_path, how):
    folder = _copy(fewshot, tmp_path / "fs")
    named = _damage(os.path.join(folder, "policy"), how)
    if how == "delete state/":  # a policy folder holds its arrays at its top
        named = os.path.join(folder, "policy")
    with pytest.raises(ValueError) as e:
        evaluate_run(folder)
    _one_line_error(e, named)
    _cli_error(["evaluate", "--fewshot", folder], named)


def test_a_damaged_few_shot_checkpoint_is_refused_on_resume(run, root, fewshot, tmp_path):
    folder = _copy(fewshot, tmp_path / "fs")
    named = _damage(os.path.join(folder, "checkpoints", "12"), "flip a byte")
    with pytest.raises(ValueError) as e:
        fault_worker.fewshot(run[0], root, folder)
    _one_line_error(e, named)


def test_a_pretraining_run_of_other_seeds_data_or_fewer_steps_is_refused(run, root, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    before = _digests(folder)
    data = to_device(load_dataset(root, "speed", "level2", "train"))
    ckpt = os.path.join(folder, "checkpoints")
    cases = [
        (dict(seeds=3), None, "another pretrain config (pretrain.seeds: 2 there, 3 here)"),
        (dict(seed=1), None, "another pretrain config (pretrain.seed: 0 there, 1 here)"),
        ({}, {"wind/level2/train.npz": "ab" * 32}, "was pretrained on other data"),
        ({}, None, "was pretrained on other data"),  # the arrays' digest is another record
        (dict(steps=8), fault_worker.data_identity(root, "speed", "level2"),
         "holds 12 steps, more than the 8 asked for"),
    ]
    for over, data_id, match in cases:
        cfg = PretrainConfig(**{**fault_worker.PRETRAIN, **over}, checkpoint_dir=ckpt)
        with pytest.raises(ValueError) as e:
            pretrain(fault_worker.MODEL, data, cfg, log=lambda m: None, data_id=data_id)
        _one_line_error(e, match)
        assert _digests(folder) == before  # nothing written, the logs included
    # the CLI (another model than this run's, and another --seeds): one line, nothing changed
    _cli_error(["pretrain", "--data", root, "--domain", "speed", "--level", "level2",
                "--out", folder, "--seeds", "3", "--steps", "12", "--chunk", "4"],
               "another model config")
    assert _digests(folder) == before


def test_a_few_shot_run_of_other_settings_is_refused(run, root, fewshot, tmp_path):
    folder = _copy(fewshot, tmp_path / "fs")
    before = _digests(folder)
    with pytest.raises(ValueError) as e:
        fewshot_run(os.path.join(run[0], "checkpoints"), root, "speed", "level2",
                    fault_worker.fewshot_target(), folder,
                    FewShotConfig(steps=12, batch_size=16), chunk=4)
    _one_line_error(e, "fewshot.batch_size: 8 there, 16 here")
    assert _digests(folder) == before
    msgs = []  # the same run again: its record, nothing else
    rec = fault_worker.fewshot(run[0], root, folder, log=msgs.append)
    assert rec["runs"] == 2 and any("nothing to do" in m for m in msgs)
    assert _digests(folder) == before


def test_a_save_cut_off_before_its_seal_resumes_from_the_step_before(run, root, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    os.remove(os.path.join(folder, "checkpoints", "12", SEAL))  # killed while sealing
    with pytest.raises(ValueError) as e:  # a load does not fall back
        load_pretrained(folder)
    _one_line_error(e, f"{os.path.join(folder, 'checkpoints', '12')} has no {SEAL}")
    msgs = []
    state, rows = fault_worker.pretrain_run(root, folder, log=msgs.append)
    assert any("removed, resuming from step 8" in m for m in msgs)
    assert [r["step"] for r in rows] == [4, 8, 12]
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(run[1].params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    load_pretrained(folder)  # sealed again


def test_a_run_killed_before_its_first_seal_starts_afresh(run, root, tmp_path):
    folder = _copy(run[0], tmp_path / "run")
    for step in ("8", "12"):
        os.remove(os.path.join(folder, "checkpoints", step, SEAL))
    msgs = []
    state, rows = fault_worker.pretrain_run(root, folder, log=msgs.append)
    assert sum("starting afresh" in m for m in msgs) == 2
    assert [r["step"] for r in rows] == [4, 8, 12]
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(run[1].params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_checkpoint_written_without_digests_is_refused(tmp_path):
    import orbax.checkpoint as ocp

    folder = str(tmp_path / "checkpoints")
    with ocp.CheckpointManager(folder) as manager:  # orbax's own, no seal, no format
        manager.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(
            {"w": np.ones(3, np.float32)}), meta=ocp.args.JsonSave({"steps": 4})))
    with pytest.raises(ValueError) as e:
        load_pretrained(folder)
    _one_line_error(e, f"{os.path.join(folder, '4')} has no {SEAL}")
    with pytest.raises(ValueError) as e:
        Checkpoints(folder).resume_step()
    _one_line_error(e, "written without digests")


def test_a_checkpoint_holds_its_meta_as_it_was_when_saved(tmp_path):
    """orbax writes on its own thread: the meta saved is the one given, not the caller's
    list as it has grown since (a run appends the next chunk's log row meanwhile)."""
    rows = [{"step": 4}]
    with Checkpoints(str(tmp_path / "checkpoints")) as ckpts:
        ckpts.save(4, {"w": np.ones(1000, np.float32)}, {"logs": rows})
        rows.append({"step": 8})
    with Checkpoints(str(tmp_path / "checkpoints")) as ckpts:
        assert ckpts.meta(4)["logs"] == [{"step": 4}]


def test_values_that_turn_non_finite_are_refused(tmp_path):
    tree = {"a": np.arange(4, dtype=np.float32), "b": np.array([1.0, np.nan], np.float32),
            "n": np.arange(3)}
    save_tree(str(tmp_path / "t"), tree)  # "b" was NaN when saved: restored as it was
    back = restore_tree(str(tmp_path / "t"), tree)
    np.testing.assert_array_equal(back["b"], tree["b"])
    with pytest.raises(ValueError, match=r"x holds NaN or inf in \['a'\], finite when saved"):
        check_finite({"a": np.array([np.inf], np.float32), "b": tree["b"]},
                     {"nonfinite": ["['b']"]}, "x")
