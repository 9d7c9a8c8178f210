"""Bad inputs to every ``duskill-mjx`` command: each is a one-line ``error: ...`` that names
the flag or the value typed, a non-zero exit, and no file created or changed. All run
in-process and stop before any work (no MJX compile).

The kinds: unknown names, values out of range, zero and negative counts, values that are
no number, shapes (the number of values, counts that must divide each other), data that
lacks what a command asks for, and outputs that exist.
"""

import hashlib
import os

import pytest
from dataset_helpers import make_traj
from table_helpers import manifest_with_speed_source

from experts import suite
from train import cli

# internal names a message must not show the user in place of a flag
INTERNAL = ("PretrainConfig", "TableConfig", "OnlineConfig", "Table2Config", "FewShotConfig",
            "SACConfig", "SuiteRequest", "replacement_lanes", "overwrite=True", "checkpoint_dir",
            "Traceback")


@pytest.fixture
def ws(tmp_path):
    """A workspace: a dataset root listing speed/source only, folders holding each
    command's outputs already, a folder of someone else's files and a plain file."""
    data = tmp_path / "data"
    manifest_with_speed_source(str(data), make_traj([5, 7], suite.configs("source", "train")[0]))
    done = tmp_path / "done"  # every command's named outputs, already there
    done.mkdir()
    for name in ("scene.png", "expert.gif", "evaluation.json", "embeddings.png",
                 "embeddings.json", "embeddings.md", "table1.md"):
        (done / name).write_bytes(b"keep " + name.encode())
    gif = tmp_path / "gif"  # a render folder with its video alone
    gif.mkdir()
    (gif / "expert.gif").write_bytes(b"keep")
    other = tmp_path / "other"  # not a run of any command
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    fewshot = tmp_path / "fewshot"  # a few-shot run folder
    fewshot.mkdir()
    (fewshot / "fewshot.json").write_text("{}")
    (tmp_path / "file.txt").write_text("a file")
    return {"data": str(data), "done": str(done), "gif": str(gif), "other": str(other),
            "fewshot": str(fewshot),
            "file": str(tmp_path / "file.txt"), "new": str(tmp_path / "new"),
            "root": str(tmp_path)}


def _snapshot(root: str) -> dict:
    """Every folder and file under ``root``: its kind, and a file's bytes' digest and mtime."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = "dir"
        for f in filenames:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = (hashlib.sha256(fh.read()).hexdigest(),
                                                 os.stat(p).st_mtime_ns)
    return out


def refused(argv, capsys, root) -> str:
    """Runs the command; asserts a non-zero exit with a one-line ``error: ...`` naming no
    internal object, and no file under ``root`` created or changed; returns the line."""
    before = _snapshot(root)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    code = e.value.code
    err = capsys.readouterr().err
    message, status = (code, 1) if isinstance(code, str) else (err.strip(), code)
    assert status not in (0, None), (argv, message)
    assert message.startswith("error: ") and "\n" not in message.strip(), (argv, message)
    assert not any(n in message for n in INTERNAL), (argv, message)
    assert _snapshot(root) == before, argv
    return message


# (argv with {placeholders} of the workspace, strings the message must contain)
CASES = [
    # ---- unknown names
    ("quickstart --domains gravity", ["--domains", "'gravity'"]),
    ("render --domain gravity", ["--domain", "'gravity'"]),
    ("render --camera side", ["--camera", "'side'"]),
    ("render --sequence puck-puck-door-drawer", ["--sequence", "puck-puck-door-drawer",
                                                 "repeats"]),
    ("render --sequence puck-drawer-button-lid", ["--sequence", "'lid'"]),
    ("datasets --levels level9 --out {new}", ["--levels", "'level9'"]),
    ("datasets --splits test --out {new}", ["--splits", "'test'"]),
    ("datasets --schedule fast --out {new}", ["--schedule", "'fast'"]),
    ("pretrain --data {data} --method dusk --out {new}", ["--method", "'dusk'"]),
    ("pretrain --data {data} --level level5 --out {new}", ["--level", "'level5'"]),
    ("fewshot --checkpoint {new} --data {data} --target nope --out {new}",
     ["--target", "'nope'", "puck-button-drawer-door_4-4-4-4"]),
    ("fewshot --checkpoint {new} --data {data} --target x --method foo", ["--method", "'foo'"]),
    ("table1 --data {data} --out {new} --methods foo", ["--methods", "'foo'"]),
    ("table1 --data {data} --out {new} --methods fist* --config fist*.negatives=others",
     ["--config", "negatives", "'others'"]),
    ("table1 --data {data} --out {new} --config fist*.negatives=batch",
     ["--config", "'fist*'", "not among --methods"]),
    ("tables {done} --out {new} --levels level9", ["--levels", "'level9'"]),
    ("embeddings --checkpoint {new} --data {data} --out {new} --projection umap",
     ["--projection", "'umap'"]),
    ("online --data {data} --out {new} --method spirl", ["--method", "'spirl'"]),
    ("online --data {data} --out {new} --target nope", ["--target", "'nope'"]),
    ("online --data {data} --out {new} --sweep discount=0.9,0.99", ["--sweep", "'discount'"]),
    ("reproduce --data {data} --out {new} --parts table4", ["--parts", "'table4'"]),
    ("reproduce --data {data} --out {new} --curve-methods dusk", ["--curve-methods", "'dusk'"]),
    ("reproduce --data {data} --out {new} --preset gpu", ["--preset", "'gpu'"]),
    # ---- ranges
    ("quickstart --omega -1 --out {new}", ["--omega", "-1", "outside the range [0, 8]"]),
    ("quickstart --omega 9 --out {new}", ["--omega", "9", "outside"]),
    ("render --omega nan --out {new}", ["--omega", "nan", "outside"]),
    ("quickstart --height 0", ["--height", "'0'", "[1, 4096]"]),
    ("render --width -5", ["--width", "'-5'"]),
    ("quickstart --width 5000", ["--width", "'5000'"]),
    ("render --fps 0", ["--fps", "'0'"]),
    ("render --fps 1000", ["--fps", "'1000'"]),
    ("datasets --seed -1 --out {new}", ["--seed", "'-1'"]),
    ("datasets --seed 2147483648 --out {new}", ["--seed", "'2147483648'"]),
    ("pretrain --data {data} --lr 0 --out {new}", ["--lr", "'0'", "> 0"]),
    ("pretrain --data {data} --lr -1e-3 --out {new}", ["--lr", "'-1e-3'"]),
    ("fewshot --checkpoint {new} --data {data} --target x --lr inf", ["--lr", "'inf'"]),
    ("table2 --data {data} --out {new} --sac alpha_lr=-1", ["--sac", "alpha_lr", "-1"]),
    ("online --data {data} --out {new} --sweep max_divergence=10,-5",
     ["--sweep", "max_divergence", "-5"]),
    ("pretrain --data {data} --seed 2147483647 --seeds 2 --out {new}",
     ["--seed 2147483647", "--seeds 2"]),
    # ---- zero and negative counts
    ("pretrain --data {data} --steps 0 --out {new}", ["--steps", "'0'", ">= 1"]),
    ("pretrain --data {data} --batch-size 0 --out {new}", ["--batch-size", "'0'"]),
    ("pretrain --data {data} --chunk 0 --out {new}", ["--chunk", "'0'"]),
    ("pretrain --data {data} --seeds 0 --out {new}", ["--seeds", "'0'"]),
    ("fewshot --checkpoint {new} --data {data} --target x --steps -1", ["--steps", "'-1'"]),
    ("fewshot --checkpoint {new} --data {data} --target x --batch-size 0",
     ["--batch-size", "'0'"]),
    ("evaluate --fewshot {fewshot} --episodes 0", ["--episodes", "'0'"]),
    ("evaluate --fewshot {fewshot} --max-steps 0", ["--max-steps", "'0'"]),
    ("datasets --train-per-config 0 --out {new}", ["--train-per-config", "'0'"]),
    ("datasets --fewshot-per-config -3 --out {new}", ["--fewshot-per-config", "'-3'"]),
    ("datasets --spare-per-config -1 --out {new}", ["--spare-per-config", "'-1'"]),
    ("datasets --max-steps 0 --out {new}", ["--max-steps", "'0'"]),
    ("render --layouts 0", ["--layouts", "'0'"]),
    ("render --frame-every 0 --video", ["--frame-every", "'0'"]),
    ("quickstart --max-steps 0", ["--max-steps", "'0'"]),
    ("table1 --data {data} --out {new} --seeds 0", ["--seeds", "'0'"]),
    ("table1 --data {data} --out {new} --episodes -1", ["--episodes", "'-1'"]),
    ("table1 --data {data} --out {new} --pretrain-steps 0", ["--pretrain-steps", "'0'"]),
    ("table1 --data {data} --out {new} --pretrain-chunk 0", ["--pretrain-chunk", "'0'"]),
    ("table1 --data {data} --out {new} --fewshot-steps 0", ["--fewshot-steps", "'0'"]),
    ("table1 --data {data} --out {new} --sample-steps 0", ["--sample-steps", "0"]),
    ("online --data {data} --out {new} --env-steps 0", ["--env-steps", "'0'"]),
    ("online --data {data} --out {new} --num-envs -2", ["--num-envs", "'-2'"]),
    ("online --data {data} --out {new} --warmup-steps -1", ["--warmup-steps", "'-1'"]),
    ("online --data {data} --out {new} --max-steps -1", ["--max-steps", "'-1'"]),
    ("online --data {data} --out {new} --checkpoint-every 0", ["--checkpoint-every", "'0'"]),
    ("table2 --data {data} --out {new} --targets-per-level 0", ["--targets-per-level", "'0'"]),
    ("table2 --data {data} --out {new} --pretrain-chunk 0", ["--pretrain-chunk", "'0'"]),
    ("embeddings --checkpoint {new} --data {data} --out {new} --windows 0",
     ["--windows", "'0'"]),
    ("embeddings --checkpoint {new} --data {data} --out {new} --seed-index -1",
     ["--seed-index", "'-1'"]),
    # ---- no number, or not a whole one
    ("pretrain --data {data} --steps 1.5 --out {new}", ["--steps", "'1.5'", "whole number"]),
    ("pretrain --data {data} --steps 1e5x --out {new}", ["--steps", "'1e5x'"]),
    ("online --data {data} --out {new} --env-steps 3e5.5", ["--env-steps", "'3e5.5'"]),
    ("render --fps fast", ["--fps", "'fast'", "not a number"]),
    ("table2 --data {data} --out {new} --sac target_kl", ["--sac", "'target_kl'",
                                                          "NAME=VALUE"]),
    ("online --data {data} --out {new} --sac lr=fast", ["--sac", "lr", "'fast'",
                                                        "must be a number"]),
    # ---- shapes: how many values, and counts that must divide
    ("quickstart --omega 1-2 --out {new}", ["--omega", "'1-2'", "2 values"]),
    ("render --omega 1-2-3-4-5", ["--omega", "'1-2-3-4-5'"]),
    ("render --sequence puck-drawer", ["--sequence", "'puck-drawer'"]),
    ("pretrain --data {data} --steps 500 --out {new}", ["--steps 500", "--chunk 1000"]),
    ("pretrain --data {data} --steps 1e4 --chunk 3000 --out {new}",
     ["--steps 10000", "--chunk 3000"]),
    ("table1 --data {data} --out {new} --pretrain-steps 300 --pretrain-chunk 200",
     ["--pretrain-steps 300", "--pretrain-chunk 200"]),
    ("online --data {data} --out {new} --env-steps 1000 --chunk-env-steps 300",
     ["--chunk-env-steps 300", "--env-steps 1000"]),
    ("online --data {data} --out {new} --tiny --env-steps 60 --chunk-env-steps 30",
     ["--chunk-env-steps 30", "--num-envs"]),
    ("online --data {data} --out {new} --pretrain-steps 25 --pretrain-chunk 10",
     ["--pretrain-steps 25", "--pretrain-chunk 10"]),
    ("table1 --data {data} --out {new} --sample-steps 5 --methods bc",
     ["--sample-steps 5", "bc"]),
    # ---- data that lacks what the command asks for
    ("table1 --data {data} --out {new} --levels level1", ["--data", "level1"]),
    ("table1 --data {data} --out {new} --domains wind --levels source", ["--data", "wind"]),
    ("pretrain --data {data} --level level2 --out {new}", ["--data", "level2"]),
    ("pretrain --data {new} --out {new}", ["--data", "manifest.json does not exist"]),
    ("online --data {data} --out {new}", ["--data", "level3"]),
    ("table2 --data {data} --out {new} --records {new}/result.json",
     ["result.json", "not a readable online record"]),
    ("embeddings --checkpoint {new} --data {data} --out {new} --domains wind",
     ["--data", "wind"]),
    ("reproduce --data {new} --out {new}", ["--data", "manifest.json does not exist"]),
    ("evaluate --fewshot {other}", ["--fewshot", "other", "not a `duskill-mjx fewshot`"]),
    ("fewshot --checkpoint {new} --data {data} --target puck-button-drawer-door_4-4-4-4 "
     "--out {new}", ["--checkpoint", "new"]),
    # ---- outputs that exist, or that name a file
    ("quickstart --out {done}", ["--out", "scene.png exists", "--overwrite"]),
    ("render --out {done}", ["--out", "scene.png exists"]),
    ("render --out {gif} --video", ["--out", "expert.gif exists"]),
    ("render --out x.jpg", ["--out", "'x.jpg'", "folder"]),
    ("render --out {file}", ["--out", "file.txt", "is a file"]),
    ("evaluate --fewshot {new} --out {done}", ["--out", "evaluation.json exists"]),
    ("evaluate --fewshot {new} --out {root}/result.json", ["--out", "result.json", "folder"]),
    ("datasets --out {other}", ["--out", "other", "not empty", "--overwrite"]),
    ("datasets --out {file}", ["--out", "file.txt", "is a file"]),
    ("pretrain --data {data} --out {other}", ["--out", "other", "no pretraining run"]),
    ("pretrain --data {data} --out {other} --overwrite", ["--out", "other",
                                                          "no pretraining run"]),
    ("fewshot --checkpoint {new} --data {data} --target puck-button-drawer-door_4-4-4-4 "
     "--out {done}", ["--out", "done", "no few-shot run"]),
    ("fewshot --checkpoint {new} --data {data} --target puck-button-drawer-door_4-4-4-4 "
     "--out {other} --overwrite", ["--out", "other", "no few-shot run"]),
    ("embeddings --checkpoint {new} --data {data} --out {done}",
     ["--out", "embeddings.png exists"]),
    ("tables {done} --out {done}", ["--out", "table1.md exists"]),
    ("tables {done} --out {new} --name ../x", ["--name", "'../x'"]),
    ("tables {new} --out {root}/t", ["SOURCE", "new", "not a folder"]),
    ("table1 --data {data} --out {file}", ["--out", "file.txt"]),
    ("online --data {data} --out {root}/run.json", ["--out", "run.json"]),
]


@pytest.mark.parametrize("argv, needles", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_a_one_line_error(argv, needles, ws, capsys):
    message = refused(argv.format(**ws).split(), capsys, ws["root"])
    for n in needles:
        assert n.format(**ws) in message, message


def test_there_are_forty_cases_or_more():
    assert len(CASES) >= 40
