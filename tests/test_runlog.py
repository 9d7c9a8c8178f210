"""Run logs (duskill_base/runlog.py): JSON lines and TensorBoard event files written as a
run goes, readable at every point (as after a kill), and a resumed log that reads as one
never stopped. The event files are read back as TFRecords of tensorboardX's Event protos,
their CRCs checked, TensorBoard's purge markers applied."""

import os

import pytest

from duskill_base.runlog import (
    RunLog,
    event_files,
    mean_scalars,
    read_jsonl,
    read_records,
    read_scalars,
)


def _scalars(row):
    return mean_scalars("pretrain", row)


def _step(row):
    return row["step"]


def _rows(n, scale=1.0):
    return [{"step": 4 * (i + 1), "wall_s": 0.5 * i, "loss": [scale * i, scale * i + 2.0],
             "rec": 1.0 / (i + 1)} for i in range(n)]


def test_rows_are_on_disk_as_each_is_appended(tmp_path):
    folder = str(tmp_path / "run")
    runlog = RunLog(folder, scalars=_scalars, step=_step)
    for i, row in enumerate(_rows(3)):
        runlog.append(row)
        # readable before the writer closes, as a kill would leave them
        assert read_jsonl(os.path.join(folder, "log.jsonl")) == _rows(3)[:i + 1]
        tags = read_scalars(folder)
        assert tags["pretrain/loss"] == [(4 * (j + 1), float(j + 1)) for j in range(i + 1)]
    runlog.close()
    tags = read_scalars(folder)
    assert set(tags) == {"pretrain/loss", "pretrain/rec"}  # not the step nor the wall time
    assert [s for s, _ in tags["pretrain/rec"]] == [4, 8, 12]
    assert tags["pretrain/rec"][1][1] == pytest.approx(0.5)


def test_a_resumed_log_drops_the_rows_after_its_checkpoint(tmp_path):
    folder = str(tmp_path / "run")
    killed = RunLog(folder, scalars=_scalars, step=_step)
    for row in _rows(3, scale=10.0):  # three chunks logged, the checkpoint holds one
        killed.append(row)
    # (no close: killed)
    with RunLog(folder, _rows(3, scale=10.0)[:1], scalars=_scalars, step=_step) as resumed:
        for row in _rows(3)[1:]:  # the resumed chunks (other values, to tell them apart)
            resumed.append(row)
    expected = _rows(3, scale=10.0)[:1] + _rows(3)[1:]
    assert read_jsonl(os.path.join(folder, "log.jsonl")) == expected
    assert len(event_files(folder)) == 2
    reference = str(tmp_path / "never_stopped")
    with RunLog(reference, scalars=_scalars, step=_step) as runlog:
        for row in expected:
            runlog.append(row)
    assert read_scalars(folder) == read_scalars(reference)
    assert [s for s, _ in read_scalars(folder)["pretrain/loss"]] == [4, 8, 12]


def test_a_write_cut_off_by_a_kill_is_left_out(tmp_path):
    folder = str(tmp_path / "run")
    with RunLog(folder, scalars=_scalars, step=_step) as runlog:
        for row in _rows(2):
            runlog.append(row)
    with open(os.path.join(folder, "log.jsonl"), "a") as f:
        f.write('{"step": 12, "lo')  # a line cut off
    assert read_jsonl(os.path.join(folder, "log.jsonl")) == _rows(2)
    (events,) = event_files(folder)
    n = len(read_records(events))
    with open(events, "ab") as f:
        f.write(b"\x20\x00\x00\x00\x00\x00\x00\x00\x01\x02")  # a record cut off
    assert len(read_records(events)) == n
    assert [s for s, _ in read_scalars(folder)["pretrain/loss"]] == [4, 8]
    with open(os.path.join(folder, "log.jsonl"), "w") as f:
        f.write('not json\n{"step": 4}\n')
    with pytest.raises(ValueError, match="log.jsonl line 1 is not JSON"):
        read_jsonl(os.path.join(folder, "log.jsonl"))


def test_mean_scalars_average_over_runs_and_skip_what_is_no_number():
    row = {"step": 8, "chunk": 2, "wall_s": 3.0, "loss": [1.0, 3.0], "alpha": 0.5,
           "phase": "train", "flag": True, "nested": [[1.0], [2.0]]}
    assert mean_scalars("train", row) == {"train/loss": 2.0, "train/alpha": 0.5}
