"""The benchmark scripts' output folder: a rerun into a folder holding a published record
stops, naming the file, before any work, unless --overwrite is given."""

import argparse
import os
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


def _cell(key, domain, level, mean, door_done, door_timed_out, episodes=10):
    """A Table-1 cell of ``episodes`` episodes whose first three stages (puck, button,
    drawer at omega 2) always complete and whose door (position 4, omega 6) completes
    ``door_done`` times and times out ``door_timed_out`` times."""
    def group(done, timed_out):
        return {"stages": episodes, "completed": done, "over_constraint": 0,
                "timed_out": timed_out, "cut_off": 0, "not_begun": episodes - done - timed_out}

    full = group(episodes, 0)
    door = group(door_done, door_timed_out)
    three = {k: 3 * v for k, v in full.items()}
    return {"key": key, "method": key.upper(), "domain": domain, "level": level, "mean": mean,
            "stages": {"by_subtask": {"puck": full, "button": full, "drawer": full,
                                      "door": door},
                       "by_omega": {"2": three, "6": door},
                       "by_position": {"1": full, "2": full, "3": full, "4": door}}}


def test_stage_losses_finds_the_stage_a_method_loses(tmp_path):
    """On a record whose answer is known: the studied method loses 0.4 stages per episode
    at the door (position 4, omega 6) to the row's best other method, as time-outs; the
    page and the JSON say so, the best other method is chosen per row, and an unknown
    method is a one-line error naming the flag."""
    import json

    import stage_losses

    cells = [_cell("a", "wind", "level2", 3.5, 5, 5), _cell("b", "wind", "level2", 3.9, 9, 1),
             _cell("c", "wind", "level2", 3.0, 0, 10)]
    path = tmp_path / "table1.json"
    path.write_text(json.dumps({"card": "card", "date": "d", "commit": "c", "cells": cells}))
    out = tmp_path / "out"
    assert stage_losses.main(["--table1", str(path), "--method", "a", "--out", str(out)]) == 0
    rec = json.loads((out / "stage_losses.json").read_text())
    (row,) = rec["rows"]
    assert row["against"] == "B"  # the best other method of the row, not c
    assert row["per_episode"]["completed"] == pytest.approx(3.5)
    assert row["per_episode"]["timed_out"] == pytest.approx(0.5)
    assert row["per_episode_against"]["timed_out"] == pytest.approx(0.1)
    top = {(g["group"], g["key"]): g["deficit"] for g in row["groups"][:3]}
    assert top == pytest.approx({("subtask", "door"): 0.4, ("omega", "6"): 0.4,
                                 ("position", "4"): 0.4})
    assert all(g["deficit"] == pytest.approx(0.0) for g in row["groups"][3:])
    page = (out / "stage_losses.md").read_text()
    assert "| wind | level2 | B | 3.50 / 3.90 | 0.50 / 0.10 |" in page
    proc = subprocess.run([sys.executable, os.path.join(_BENCH, "stage_losses.py"),
                           "--table1", str(path), "--method", "a", "--against", "z", "--out",
                           str(tmp_path / "o2")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--against 'z': no such method" in proc.stderr


def test_zsigma_choice_reads_the_omega_of_a_chosen_embedding():
    """On synthetic embeddings whose answer is known (one cluster per omega class): a
    choice drawn from the true class's cluster reads as that class, one from another
    class's cluster does not; chance is the most frequent true class's share."""
    import numpy as np
    import zsigma_choice

    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 6)) * 4.0
    labels = np.repeat(np.arange(5), 40)
    z = centres[labels] + rng.normal(size=(200, 6))
    truth = np.array([0, 0, 1, 3, 3, 3, 4, 2])
    right = centres[truth] + 0.5 * rng.normal(size=(8, 6))
    wrong = centres[(truth + 1) % 5] + 0.5 * rng.normal(size=(8, 6))
    out = zsigma_choice.omega_choice(z, labels, {"right": right, "wrong": wrong}, truth)
    assert out["train_accuracy"] > 0.95
    assert out["right"]["accuracy"] == 1.0 and out["wrong"]["accuracy"] == 0.0
    assert out["chance"] == 3 / 8
    with pytest.raises(ValueError, match="one omega class"):
        zsigma_choice.omega_choice(z, np.zeros(200, int), {"x": right}, truth)


def test_fewshot_fit_separates_learning_the_target_from_learning_its_demonstrations():
    """On toy data whose answer is known: BC fine-tuned on one trajectory. Held out on that
    same trajectory, the held-out loss falls as the training loss does; held out on a
    trajectory of unrelated actions, it ends far above. A probe interval that does not
    divide the steps is refused."""
    import fewshot_fit
    import jax
    import jax.numpy as jnp
    import numpy as np

    from duskill_mjx.data import DeviceDataset, stack_datasets
    from duskill_mjx.fewshot import FewShotConfig, make_fewshot_fit
    from duskill_mjx.methods.bc import BCConfig, make_bc_method

    rng = np.random.default_rng(0)

    def trajectory():
        obs = rng.uniform(-1, 1, (1, 41, 4)).astype(np.float32)
        act = rng.uniform(-0.9, 0.9, (1, 40, 2)).astype(np.float32)
        return DeviceDataset(observations=jnp.asarray(obs), actions=jnp.asarray(act),
                             valid=jnp.ones((1, 40), bool), omega=jnp.full((1, 40), 4.0),
                             subtask=jnp.zeros((1, 40), jnp.int32),
                             stage=jnp.zeros((1, 40), jnp.int32),
                             lengths=jnp.full((1,), 40, jnp.int32))

    train, other = trajectory(), trajectory()
    method = make_bc_method(BCConfig(obs_size=4, action_size=2, hidden=32, depth=2))
    params = jax.tree.map(lambda x: jnp.stack([x, x]), method.init(jax.random.PRNGKey(0)))
    config = FewShotConfig(steps=300, batch_size=32, lr=3e-3)
    itself, unseen = (fewshot_fit.fit_curves(method, params, [train], held, config, 50, 40,
                                             jax.random.PRNGKey(1))[0]
                      for held in (train, other))
    assert itself["held_loss"].shape == (2, 6) and itself["train_loss"].shape == (2, 6)
    np.testing.assert_allclose(itself["train_loss"], unseen["train_loss"], rtol=1e-5)
    for c in (itself["train_loss"], itself["held_loss"]):
        assert c[:, -1].mean() < c[:, 0].mean() - 0.5
    assert unseen["held_loss"][:, -1].mean() > itself["held_loss"][:, -1].mean() + 1.0
    record, lines = fewshot_fit.summarize({0: itself}, [1], 50)
    assert record["1"]["steps"] == [50, 100, 150, 200, 250, 300] and len(lines) == 8
    demos = stack_datasets([train], method.horizon)
    with pytest.raises(ValueError, match="every=40 must be an int >= 1 dividing the 300"):
        make_fewshot_fit(method, demos, config, probe=lambda p, q: {}, every=40)


def test_decoder_fit_reconstruction_reads_a_known_error_per_subtask():
    """Decoded actions equal to the recorded ones for sub-task 0 and off by noise of std 0.1
    per action dimension for sub-task 2: errors 0 and 4 x 0.01 (4 dimensions); the baseline
    is the spread of the sub-task's actions about their mean."""
    import decoder_fit
    import numpy as np

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (400, 10, 4))
    sub = np.repeat([0, 2], 200)
    decoded = actions + np.where(sub[:, None, None] == 2, rng.normal(0, 0.1, actions.shape), 0)
    out = decoder_fit.reconstruction(decoded, actions, sub)
    assert sorted(out) == [0, 2] and out[0]["windows"] == 200
    assert out[0]["mse"] == 0.0 and out[0]["ratio"] == 0.0
    np.testing.assert_allclose(out[2]["mse"], 0.04, rtol=0.05)
    np.testing.assert_allclose(out[2]["baseline"], 4 / 3, rtol=0.05)  # uniform(-1, 1): 1/3 each


def test_load_checkpoint_keeps_the_seeds_of_the_level_asked_for(monkeypatch, capsys):
    """A pretraining run of two datasets (Table 2's: Source then Level 3, 3 seeds each,
    dataset-major) gives the probes the 3 seeds of --level's training set; a level the run
    did not pretrain on, or a run whose record names no files, is a usage error."""
    import numpy as np

    import train.pretrain

    params = {"w": np.arange(6.0)[:, None] * np.ones((6, 2))}
    meta = {"datasets": 2, "data": {"speed/source/train.npz": "a",
                                    "speed/level3/train.npz": "b"}}
    monkeypatch.setattr(train.pretrain, "load_pretrained", lambda path: ("m", params, meta))
    p = argparse.ArgumentParser(prog="bench")
    report.add_model_arguments(p, level="source", data_help="", target_help="",
                               checkpoint_help="")
    args = lambda *a: p.parse_args(["--checkpoint", "ck", "--data", "d", *a])  # noqa: E731
    _, kept, _ = report.load_checkpoint(p, args("--level", "level3"))
    assert kept["w"][:, 0].tolist() == [3.0, 4.0, 5.0]
    _, kept, _ = report.load_checkpoint(p, args())
    assert kept["w"][:, 0].tolist() == [0.0, 1.0, 2.0]
    with pytest.raises(SystemExit):
        report.load_checkpoint(p, args("--level", "level2"))
    assert "none of them speed/level2/train.npz" in capsys.readouterr().err
    meta["data"] = {"arrays_sha256": "c"}
    with pytest.raises(SystemExit):
        report.load_checkpoint(p, args("--level", "level3"))
    assert "holds runs of 2 datasets" in capsys.readouterr().err
