"""A table run's records (train.cells): corrupt cells and model records are refused, and
the cells of several runs gather into one table (no MJX)."""

import os

import pytest
from table_helpers import write_cell

from train.cells import cell_path, gather_cells, load_cell, load_models
from train.table_config import TableConfig
from train.table_report import write_tables


def test_corrupt_cell_is_refused(tmp_path):
    out = str(tmp_path / "out")
    path = cell_path(out, "duskill", "speed", "source")
    os.makedirs(os.path.dirname(path))
    with open(path, "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_cell(out, "duskill", "speed", "source")
    with open(path, "w") as f:
        f.write('{"format": "something else"}')
    with pytest.raises(ValueError, match="is not a duskill-mjx-cell-v1 cell"):
        load_cell(out, "duskill", "speed", "source")


def test_corrupt_or_missing_models_record_is_refused(tmp_path):
    out = str(tmp_path / "out")
    path = os.path.join(out, "models", "spirl-c", "speed_source")
    os.makedirs(path)
    with pytest.raises(FileNotFoundError, match="no pretrained models for spirl-c"):
        load_models(out, "spirl-c", "speed", "source")  # models without their record
    with open(path + ".json", "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError, match="speed_source.json is not valid JSON"):
        load_models(out, "spirl-c", "speed", "source")


def test_gather_cells_makes_one_table_of_several_runs(tmp_path):
    """Cells of runs made elsewhere join one table; a conflict is refused before any write."""
    a, b, out = (str(tmp_path / n) for n in ("a", "b", "out"))
    write_cell(a, "DuSkill", "speed", "source", 3.9)
    write_cell(a, "SPiRL-c*", "speed", "level3", 3.2)
    write_cell(b, "DuSkill", "speed", "level3", 3.4)
    # the same cell in two sources with the same bytes is fine
    write_cell(b, "SPiRL-c*", "speed", "level3", 3.2)
    keys = gather_cells([a, b], out)
    assert keys == [("duskill", "speed", "level3"), ("duskill", "speed", "source"),
                    ("spirl-c*", "speed", "level3")]
    write_tables(TableConfig(data="-", out=out, methods=("spirl-c*", "duskill"),
                             domains=("speed",)))
    md = open(os.path.join(out, "table1.md")).read()
    assert "| speed | level3 | 3.20 ± 0.10 | 3.12 ± 0.22 | 3.40 ± 0.10 | 3.81 ± 0.06 |" in md
    assert "duskill/speed: 12.8%" in md  # 1 - 3.4 / 3.9, across the two sources

    c = str(tmp_path / "c")  # another run's different copy of a cell already gathered
    write_cell(c, "DuSkill", "speed", "level3", 2.0)
    write_cell(c, "DuSkill", "wind", "level3", 2.0)
    with pytest.raises(ValueError, match="different content"):
        gather_cells([b, c], str(tmp_path / "out2"))
    assert not (tmp_path / "out2").exists()
    # a selection gathers only its cells: the conflict outside it neither blocks nor travels
    assert gather_cells([b, c], str(tmp_path / "out3"), domains=("wind",)) == [
        ("duskill", "wind", "level3")]
    assert gather_cells([a, b], str(tmp_path / "out3"), methods=("spirl-c*",),
                        levels=("level3",)) == [("spirl-c*", "speed", "level3")]
    assert sorted(os.listdir(tmp_path / "out3" / "cells")) == ["duskill", "spirl-c*"]
    assert load_cell(str(tmp_path / "out3"), "duskill", "speed", "level3") is None
    with pytest.raises(ValueError, match="exists and differs"):
        gather_cells([c], out)
    assert load_cell(out, "duskill", "wind", "level3") is None  # nothing written
    gather_cells([c], out, overwrite=True)
    assert load_cell(out, "duskill", "speed", "level3")["mean"] == 2.0

    bad = tmp_path / "bad" / "cells" / "duskill"
    bad.mkdir(parents=True)
    (bad / "speed-source.json").write_text("{}")
    with pytest.raises(ValueError, match="speed-source.json is not a cell"):
        gather_cells([str(tmp_path / "bad")], out)
    with pytest.raises(ValueError, match="has no cells/ folder"):
        gather_cells([str(tmp_path / "nothing")], out)
