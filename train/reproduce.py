"""Everything the paper reports, from one command: Tables 1, 2 and 3 and the few-shot
sample-efficiency figure (``duskill-mjx reproduce``).

All parts share one output folder, so cells are computed once: Table 3's DuSkill column
is Table 1's Level-3 cells, Table 2 reuses Table 1's pretrained speed models, and the
sample-efficiency curve fine-tunes Table 1's Level-3 models. Every finished cell is
cached (``cells/``), so a rerun computes only what is missing. The presets ("paper",
"cpu") are :mod:`train.presets`'.

Layout of ``out``::

    cells/ models/ embeddings/     Table 1 / 3 cells, pretrained parameters, embeddings
    table1.{md,csv,json}           Table 1 (6 methods x 3 domains x 4 levels)
    table3.{md,csv,json}           Table 3 (DU, HDU, DuSkill at Level 3)
    table2/                        Table 2 and its learning curves (train.table2)
    curves/                        each method's curve points, cached like the cells
    fewshot_curve.{csv,json,png,pdf}  stages completed against few-shot trajectories
    reproduce.json                 what ran, on which card, how long each part took
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Optional

import jax

from duskill_base.distributed import on_main
from duskill_base.files import jsonable, read_json, sha256_file, write_json, write_text
from duskill_mjx.methods import TABLE1_METHODS, TABLE3_METHODS
from experts import suite
from experts.manifest import find_entry, manifest_path, read_manifest
from train.cells import load_cell
from train.plots import fewshot_curve_figure, save_figure
from train.presets import CPU_TABLE2, check_table_preset, curve_shots, table_preset, tiny_preset
from train.table1 import fewshot_curve, missing_cells, run_method, run_table
from train.table2 import run_table2
from train.table2_config import Table2Config
from train.table_config import TableConfig

# The paper's sample-efficiency figure compares these (FIST: our FIST*).
CURVE_METHODS = ("duskill", "spirl-c", "spirl-c*", "fist*")
# Its few-shot trajectory counts.
CURVE_SHOTS = (1, 3, 5, 10, 20)
PARTS = ("table1", "table3", "table2", "curve")


def reproduce(data: str, out: str, *, preset: str = "paper", shots_data: Optional[str] = None,
              parts=PARTS, curve_methods=CURVE_METHODS, log: Callable[[str], None] = print) -> dict:
    """Runs the requested ``parts`` into ``out`` (see the module doc); returns the record.

    ``shots_data``: a dataset root with >= max(shots) few-shot trajectories per target
    (``duskill-mjx datasets --splits fewshot --fewshot-per-config 20``); the curve is
    skipped without it. ``curve_methods``: the curve's methods (default the paper's figure's,
    :data:`CURVE_METHODS`), e.g. a subset that fits one GPU call.
    """
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"unknown parts {sorted(unknown)}; known: table1 table3 table2 curve")
    check_table_preset(preset)  # Table 2 alone would otherwise run the paper's preset
    curve_methods = tuple(curve_methods)
    shots = curve_shots(preset, CURVE_SHOTS)
    if "curve" in parts:  # a bad method name or short shots data fails before any table runs
        table_preset("paper", data, out, curve_methods, ("level3",))
        if shots_data is not None:
            check_shots_data(shots_data, shots)
    # both tables' cached cells are checked before either computes (missing_cells refuses
    # one of other settings), so Table 3's cannot stop the run after Table 1's work
    cells = {"table1": (TABLE1_METHODS, ("source", "level1", "level2", "level3")),
             "table3": (TABLE3_METHODS, ("level3",))}  # (methods, levels)
    for part in ("table1", "table3"):
        if part in parts:
            missing_cells(table_preset(preset, data, out, *cells[part]))
    record = dict(preset=preset, device=jax.devices()[0].device_kind, wall_s={})
    if "table1" in parts:
        t0 = time.perf_counter()
        run_table(table_preset(preset, data, out, *cells["table1"]), log)
        record["wall_s"]["table1"] = time.perf_counter() - t0
    if "table3" in parts:
        t0 = time.perf_counter()
        run_table(table_preset(preset, data, out, *cells["table3"]), log, name="table3")
        record["wall_s"]["table3"] = time.perf_counter() - t0
    if "table2" in parts:
        t0 = time.perf_counter()
        extra = {**tiny_preset(), **CPU_TABLE2} if preset == "cpu" else {}
        # The paper preset reuses Table 1's speed models; the CPU preset's tiny networks
        # differ from Table 2's tiny preset, so it pretrains its own.
        run_table2(Table2Config(data=data, out=os.path.join(out, "table2"),
                                models=out if preset == "paper" else None, **extra), log)
        record["wall_s"]["table2"] = time.perf_counter() - t0
    if "curve" in parts:
        if shots_data is None:
            log("sample-efficiency curve skipped: no --shots-data")
        else:
            t0 = time.perf_counter()
            cfg = table_preset(preset, data, out, curve_methods, ("level3",))
            curves = [cached_curve(cfg, m, shots_data, shots, log) for m in curve_methods]
            on_main("fewshot curve", lambda: write_curve(out, curves, shots))
            record["wall_s"]["curve"] = time.perf_counter() - t0
    on_main("reproduce record", lambda: write_json(os.path.join(out, "reproduce.json"), record))
    return record


def check_shots_data(shots_data: str, shots) -> None:
    """Raises ValueError, naming the file, unless ``shots_data``'s manifest lists a few-shot
    set of at least max(shots) trajectories for every speed Level-3 target (what the curve
    fine-tunes on), so that a short or wrong folder fails before the tables run, not after.
    """
    if not shots or min(shots) < 1:
        raise ValueError(f"shots {list(shots)}: every count must be at least 1")
    manifest = read_manifest(shots_data)
    for target in suite.configs("level3", "fewshot"):
        try:
            entry = find_entry(manifest, "speed", "level3", "fewshot", target)
        except ValueError as e:
            raise ValueError(f"{manifest_path(shots_data)}: {e}") from None
        if entry["trajectories"] < max(shots):
            raise ValueError(
                f"{manifest_path(shots_data)}: {entry['file']} has {entry['trajectories']} "
                f"trajectories, the curve needs {max(shots)} (`duskill-mjx datasets --splits "
                f"fewshot --fewshot-per-config {max(shots)}`)")


def cached_curve(cfg: TableConfig, name: str, shots_data: str, shots,
                 log: Callable[[str], None] = print) -> dict:
    """Method ``name``'s sample-efficiency record (:func:`train.table1.fewshot_curve`, speed
    Level 3), cached in ``cfg.out/curves/`` so that a rerun, or a later call that adds
    another method, computes only the missing curves.

    The cache holds what the points depend on: the shots, episodes, episode cap, seed,
    few-shot schedule, the few-shot data (its manifest's sha256) and the Level-3 cell's
    pretraining identity (its cell is computed first where it is missing).

    Raises:
      ValueError: a corrupt cache file, or one made under other settings (naming them).
    """
    cell = load_cell(cfg.out, name, "speed", "level3")
    if cell is None:
        run_method(cfg, name, [("speed", "level3")], log)
        cell = load_cell(cfg.out, name, "speed", "level3")
    shots_sha = sha256_file(manifest_path(shots_data))
    settings = json.loads(json.dumps(jsonable(dict(
        shots=list(shots), episodes=cfg.episodes, max_steps=cfg.max_steps, seed=cfg.seed,
        fewshot=dataclasses.asdict(cfg.fewshot), shots_data=shots_sha,
        pretrain_identity=cell.get("pretrain_identity")))))
    path = os.path.join(cfg.out, "curves", f"{name.lower()}_speed_level3.json")
    kept = read_json(path, "delete it to recompute the curve")
    if kept is not None:
        was = kept.get("settings", {})
        diff = sorted(k for k in set(was) | set(settings) if was.get(k) != settings.get(k))
        if diff:
            raise ValueError(f"{path} was computed with other settings ({', '.join(diff)}); "
                             "use another --out, or delete it to recompute the curve")
        log(f"[{kept['method']}] few-shot curve cached in {path}")
        return {**kept, "curve": {int(k): tuple(v) for k, v in kept["curve"].items()}}
    rec = fewshot_curve(cfg, name, "speed", "level3", shots_data, shots, log)
    on_main(f"fewshot curve {name}", lambda: write_json(
        path, {**rec, "curve": {str(k): list(v) for k, v in rec["curve"].items()},
               "settings": settings}))
    return rec


def write_curve(out: str, curves: list[dict], shots) -> None:
    """fewshot_curve.csv / .json / .png / .pdf from :func:`train.table1.fewshot_curve` records."""
    rows = ["method,domain,level,trajectories,mean,std,seeds,device"]
    for c in curves:
        for k, (m, s) in c["curve"].items():
            rows.append(f"{c['method']},{c['domain']},{c['level']},{k},{m:.4f},{s:.4f},"
                        f"{c['seeds']},{c['device']}")
    write_text(os.path.join(out, "fewshot_curve.csv"), "\n".join(rows) + "\n")
    write_json(os.path.join(out, "fewshot_curve.json"), curves)
    save_figure(fewshot_curve_figure(curves), os.path.join(out, "fewshot_curve.png"))



__all__ = ["CURVE_METHODS", "CURVE_SHOTS", "PARTS", "cached_curve", "check_shots_data",
           "reproduce", "write_curve"]
