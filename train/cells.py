"""The records of a few-shot table run under its output folder, and what decides whether
a run may reuse them.

* A *cell* (method, domain, level) is ``cells/<method>/<domain>_<level>.json``
  (:data:`CELL_FORMAT`): its scores, the method's config (:func:`cell_config`) and the
  protocol it was computed under (:func:`cell_protocol`). A run reuses a cached cell only
  if both match (:func:`check_cached_cell`).
* A cell's pretrained parameters are ``models/<method>/<domain>_<level>/`` (an orbax
  checkpoint, leading axis = seed) beside their record ``<domain>_<level>.json``
  (:func:`pretrain_identity`, seeds, final loss, who pretrained them), for the embedding
  figure, online RL and a twin method of the same pretraining.
* :func:`gather_cells` copies the cells of runs made elsewhere into one folder.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from typing import Optional

import jax
import orbax.checkpoint as ocp

from duskill_base.distributed import on_main
from duskill_base.files import jsonable, read_json, write_json, write_text
from duskill_base.lanes import to_host
from duskill_mjx.config import pretraining_view
from duskill_mjx.methods import make_method, method_names
from envs.tasks import parse_domain
from experts import suite
from experts.manifest import find_entry
from train.checkpoints import ORBAX_ON_MAIN
from train.table_config import TableConfig

CELL_FORMAT = "duskill-mjx-cell-v1"


def cell_path(out: str, method: str, domain: str, level: str) -> str:
    return os.path.join(out, "cells", method.lower(), f"{domain}_{level}.json")


def load_cell(out: str, method: str, domain: str, level: str) -> Optional[dict]:
    """The cached cell, or None. A corrupt or foreign file raises ValueError naming it."""
    path = cell_path(out, method, domain, level)
    cell = read_json(path, "delete it to recompute the cell")
    if cell is None:
        return None
    if cell.get("format") != CELL_FORMAT:
        raise ValueError(f"{path} is not a {CELL_FORMAT} cell; delete it to recompute")
    return cell


def cell_config(method) -> dict:
    """What a cell records of its method: the table name and every config field, as JSON
    reads them back."""
    return jsonable({"method": method.name, **dataclasses.asdict(method.config)})


def check_cached_config(cell: dict, method, path: str) -> None:
    """Refuses a cached cell computed under another config of its method (another
    ``--config``, or a default changed since), naming the fields that differ.

    Raises:
      ValueError: the recorded config differs from ``method``'s.
    """
    kept = cell.get("config", {})
    now = cell_config(method)
    was = lambda d, k: d.get(k, "<absent>")
    diff = sorted(k for k in set(kept) | set(now) if was(kept, k) != was(now, k))
    if diff:
        shown = ", ".join(f"{k}: cached {was(kept, k)!r}, now {was(now, k)!r}" for k in diff)
        raise ValueError(f"{path} was computed with another config of {method.name} ({shown}); "
                         "use another --out, or delete the cell to recompute it")


def _protocol_parts(cfg: TableConfig, name: str, method, domain: str, level: str,
                    manifest: dict) -> dict:
    """:func:`cell_protocol`'s fields, each as a function that computes it (a check asks
    only for the fields a cached cell records)."""
    return dict(
        pretrain_identity=lambda: pretrain_identity(cfg, name, method, domain, level, manifest),
        episodes_per_target_and_seed=lambda: cfg.episodes,
        max_steps=lambda: cfg.max_steps,
        fewshot=lambda: dataclasses.asdict(cfg.fewshot),
        fewshot_data=lambda: {t.name: find_entry(manifest, domain, level, "fewshot", t)["sha256"]
                              for t in suite.configs(level, "fewshot")})


def cell_protocol(cfg: TableConfig, name: str, method, domain: str, level: str,
                  manifest: dict) -> dict:
    """What a cell's numbers depend on beside its method's config, as its record keeps them
    (JSON values): the pretraining identity (program, config, steps, seeds, first seed,
    training set), the evaluation episodes per target and seed and their cap
    (``max_steps``, None: the env's), the few-shot schedule, and the sha256 of each
    target's few-shot set (``fewshot_data``)."""
    parts = _protocol_parts(cfg, name, method, domain, level, manifest)
    return {k: jsonable(f()) for k, f in parts.items()}


def check_cached_cell(cell: dict, cfg: TableConfig, name: str, method, domain: str,
                      level: str, manifest: dict) -> None:
    """Refuses a cached cell that this run would not compute the same way: another config
    of its method (:func:`check_cached_config`), or another :func:`cell_protocol` (a
    ``--seeds``, ``--seed``, ``--episodes``, ``--pretrain-steps``, ``--max-steps``, few-shot
    setting or dataset other than the cell's), naming what differs. A protocol field the
    cell does not record is not compared (the published Table 3 cells record neither
    ``max_steps`` nor ``fewshot_data``).

    Raises:
      ValueError: the cell was computed otherwise.
    """
    path = cell_path(cfg.out, name, domain, level)
    check_cached_config(cell, method, path)
    parts = _protocol_parts(cfg, name, method, domain, level, manifest)
    now = {k: jsonable(f()) for k, f in parts.items() if k in cell}
    diff = sorted(k for k in now if cell[k] != now[k])
    if diff:
        shown = "; ".join(f"{k}: cached {cell[k]!r}, now {now[k]!r}" for k in diff)
        raise ValueError(f"{path} was computed under other settings ({shown}); use another "
                         "--out, or delete the cell to recompute it")


def pretrain_identity(cfg: TableConfig, name: str, method, domain: str, level: str,
                      manifest: dict) -> dict:
    """What a cell's pretrained models depend on: the pretraining program (the method's
    ``pretrain_name``, else its registry name, and its config), the schedule (steps, seeds,
    first seed) and the training set (its sha256). Cells of two methods with equal
    identities have the same models (a run trains as it would alone: the sampler draws a
    dataset's windows whatever is stacked beside it). The config's sampler fields
    (:data:`duskill_mjx.config.SAMPLER_FIELDS`) are recorded at their defaults, since
    pretraining does not read them: a cell evaluated with a DDIM sampler loads the models
    of the full sampler's cell."""
    config = jsonable(dataclasses.asdict(pretraining_view(method.config)))
    return dict(pretrain=method.pretrain_name or name.lower(), config=config,
                steps=cfg.pretrain_steps or method.config.num_steps, seeds=cfg.seeds,
                seed=cfg.seed, data=find_entry(manifest, domain, level, "train")["sha256"])


def models_path(out: str, name: str, domain: str, level: str) -> str:
    return os.path.join(out, "models", name.lower(), f"{domain}_{level}")


def models_info(out: str, name: str, domain: str, level: str) -> Optional[dict]:
    """The record kept beside a cell's models (``<models>.json``: identity, seeds, final
    loss, who pretrained them), or None where there is none."""
    return read_json(models_path(out, name, domain, level) + ".json",
                      "delete it and its models folder")


def save_models(out: str, name: str, domain: str, level: str, params, info: dict) -> None:
    """The models first, then their record: a record always names models that exist. In a
    run of several processes every process calls this (the parameters are gathered) and
    process 0 alone writes."""
    path = models_path(out, name, domain, level)
    params = to_host(params)

    def save():
        if os.path.exists(path + ".json"):
            os.remove(path + ".json")
        _save_params(path, params)
        write_json(path + ".json", info)

    on_main(f"models {name} {domain}/{level}", save)


def _save_params(path: str, params) -> None:
    if os.path.exists(path):  # a recomputed cell replaces its own models only
        shutil.rmtree(path)
    with ocp.StandardCheckpointer(multiprocessing_options=ORBAX_ON_MAIN) as ckpt:
        ckpt.save(os.path.abspath(path), params)


def load_models(out: str, name: str, domain: str, level: str, method=None):
    """The pretrained parameters a table run kept for a cell: leaves (seeds, ...).

    Raises:
      FileNotFoundError: the cell was not computed (or its models were deleted).
    """
    path = models_path(out, name, domain, level)
    kept = models_info(out, name, domain, level)  # how many seeds
    if kept is None or not os.path.isdir(path):
        raise FileNotFoundError(f"no pretrained models for {name} {domain}/{level} in {out}; "
                                "run the table for that cell first")
    method = method or make_method(name)
    one = jax.eval_shape(method.init, jax.random.PRNGKey(0))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct((kept["seeds"],) + x.shape, x.dtype),
                            one)
    with ocp.StandardCheckpointer() as ckpt:
        return ckpt.restore(os.path.abspath(path), abstract)


def gather_cells(sources, out: str, overwrite: bool = False, methods=None, domains=None,
                 levels=None) -> list[tuple[str, str, str]]:
    """Copies the cells of table runs made elsewhere (other machines, other calls) into
    ``out/cells/``, so that :func:`train.table_report.write_tables` can make one table of them all.

    Args:
      sources: folders that each hold a ``cells/`` folder (a table run's ``--out``).
      out: the folder to gather into (created if missing; may be one of ``sources``).
      overwrite: replace a cell that ``out`` already holds with different content.
      methods, domains, levels: gather only the cells of these method keys, domains and
        levels (None: every one). The others are still checked but neither copied nor
        compared, so a source may hold cells of another table.

    Returns:
      (method key, domain, level) of every cell now in ``out`` from ``sources``, sorted.

    Raises:
      ValueError, before anything is written: a source without ``cells/``; a file under
        it that is not ``<method>/<domain>_<level>.json`` of a known method, domain and
        level; a corrupt or foreign cell; one cell in two sources with different
        content; or, without ``overwrite``, a different cell already in ``out``.
    """
    found = {}  # (method, domain, level) -> (path, text)
    for src in sources:
        root = os.path.join(src, "cells")
        if not os.path.isdir(root):
            raise ValueError(f"{src} has no cells/ folder (it should be a table run's --out)")
        for method in sorted(os.listdir(root)):
            if method.lower() not in method_names() or not os.path.isdir(
                    os.path.join(root, method)):
                raise ValueError(f"{os.path.join(root, method)}: not a folder of a known "
                                 f"method ({', '.join(method_names())})")
            for fname in sorted(os.listdir(os.path.join(root, method))):
                stem, ext = os.path.splitext(fname)
                domain, _, level = stem.partition("_")
                path = os.path.join(root, method, fname)
                try:
                    if ext != ".json":
                        raise ValueError("not a .json file")
                    parse_domain(domain)
                    suite.parse_level(level)
                except ValueError as e:
                    raise ValueError(f"{path} is not a cell <domain>_<level>.json ({e})") from None
                load_cell(src, method, domain, level)  # refuses corrupt and foreign files
                key = (method.lower(), domain, level)
                if any(sel is not None and k not in sel
                       for k, sel in zip(key, (methods, domains, levels))):
                    continue
                with open(path) as f:
                    text = f.read()
                if key in found and found[key][1] != text:
                    raise ValueError(f"{found[key][0]} and {path} are the same cell with "
                                     f"different content; gather from one of them")
                found.setdefault(key, (path, text))
    pending = []  # (dest, text): the cells out lacks or holds with other content
    for key, (path, text) in found.items():
        dest = cell_path(out, *key)
        if os.path.exists(dest):
            with open(dest) as f:
                if f.read() == text:
                    continue  # already there (e.g. out is one of the sources)
            if not overwrite:
                raise ValueError(f"{dest} exists and differs from {path}; pass overwrite "
                                 f"to replace it")
        pending.append((dest, text))

    def write():  # process 0 alone writes
        for dest, text in pending:
            write_text(dest, text)

    on_main("gathered cells", write)
    return sorted(found)


__all__ = ["CELL_FORMAT", "cell_config", "cell_path", "cell_protocol", "check_cached_cell",
           "check_cached_config", "gather_cells", "load_cell", "load_models", "models_info",
           "models_path", "pretrain_identity", "save_models"]
