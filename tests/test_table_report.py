"""The table files (train.table_report): the time by phase counts each pass once, and a
table names the settings its cells were computed under (no MJX)."""

import json
import os

from table_helpers import write_cell

from duskill_base.files import write_json
from train.cells import cell_path
from train.table_config import TableConfig
from train.table_report import time_lines, write_tables


def test_time_lines_count_each_pass_and_its_pretraining_once():
    """A pass's cells share its pretraining program and its few-shot and evaluation times:
    the time table counts each once per pass, and a twin's loaded models by their loading."""
    def cell(method, pretrained_by, pretrain, fewshot, evaluate, first=None):
        w = dict(pretrain=pretrain, fewshot=fewshot, evaluate=evaluate, evaluate_compile=5.0)
        if first is not None:
            w["pretrain_first_chunk_s"] = first
        return dict(method=method, pretrained_by=pretrained_by, wall_s=w)

    cells = {("spirl-c", "speed", "source"): cell("SPiRL-c", "spirl-c", 100.0, 10.0, 50.0, 20.0),
             ("spirl-c", "speed", "level3"): cell("SPiRL-c", "spirl-c", 100.0, 10.0, 50.0, 20.0),
             ("spirl-c", "wind", "source"): cell("SPiRL-c", "spirl-c", 80.0, 9.0, 40.0, 15.0),
             ("spirl-c*", "speed", "source"): cell("SPiRL-c*", "spirl-c", 1.0, 12.0, 60.0),
             ("spirl-c*", "speed", "level3"): cell("SPiRL-c*", "spirl-c", 2.0, 12.0, 60.0),
             ("bc", "speed", "source"): None}
    lines = time_lines(cells, {"spirl-c": "SPiRL-c", "spirl-c*": "SPiRL-c*"})
    assert "| SPiRL-c | 2 | 3 | 180 (35) | 19 | 90 (10) | 289 |" in lines
    assert "| SPiRL-c* | 1 | 2 | 3 (0) | 12 | 60 (5) | 75 |" in lines
    assert "| all | 3 | 5 | 183 (35) | 31 | 150 (15) | 364 |" in lines
    assert time_lines({("bc", "speed", "source"): None}, {}) == []


def test_table_names_the_settings_its_cells_were_computed_under(tmp_path):
    """A table of cells from several runs says where their settings differ; cells that
    record no protocol fields add nothing."""
    out = str(tmp_path / "out")
    fewshot = dict(steps=2000, batch_size=128, lr=None)
    for level, steps, episodes in (("source", 100000, 10), ("level3", 100, 1)):
        write_cell(out, "DuSkill", "speed", level, 3.5, episodes_per_target_and_seed=episodes,
                   max_steps=None, fewshot=fewshot,
                   pretrain_identity=dict(pretrain="duskill", config={}, steps=steps, seeds=3,
                                          seed=0, data="sha"))
    write_cell(out, "BC", "speed", "source", 3.9)
    cfg = TableConfig(data="-", out=out, methods=("bc", "duskill"), domains=("speed",),
                      levels=("source", "level3"))
    write_tables(cfg)
    md = open(os.path.join(out, "table1.md")).read()
    assert "episodes per target and seed: 1 / 10" in md
    assert "evaluation cap (steps): env's" in md
    assert "DuSkill pretraining steps: 100 / 100000; DuSkill first seed: 0" in md
    assert ("different settings** (episodes per target and seed, DuSkill pretraining steps)"
            in md)
    assert "BC pretraining" not in md  # its cell records no protocol

    write_json(cell_path(out, "duskill", "speed", "level3"),
               json.load(open(cell_path(out, "duskill", "speed", "source"))) | dict(
                   level="level3"))
    write_tables(cfg)
    md = open(os.path.join(out, "table1.md")).read()
    assert "settings: episodes per target and seed: 10;" in md
    assert "different settings" not in md
