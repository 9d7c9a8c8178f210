"""Pieces shared by the benchmark scripts: the check of their count options, the output
folder's options and the refusal to replace its files unasked, the options naming a
pretraining run and a dataset and their loading with one-line errors, and the tail, the
JSON record and the Markdown table of a run written atomically into the output folder and
the table printed."""

from __future__ import annotations

import argparse
import os


def require_positive(parser: argparse.ArgumentParser, args: argparse.Namespace,
                     *names: str) -> None:
    """A usage error (``parser.error``) naming the first of ``names`` (argparse dests) whose
    value is below 1."""
    for name in names:
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")


def add_out_arguments(parser: argparse.ArgumentParser, default: str | None = None,
                      help: str | None = None) -> None:
    """``--out`` (the results folder; required when ``default`` is None) and
    ``--overwrite``, which ``refuse_overwrite`` reads."""
    if default is None:
        parser.add_argument("--out", required=True, help=help)
    else:
        parser.add_argument("--out", default=default, help=help or f"default: {default}")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace result files of the same name already in --out")


def refuse_overwrite(parser: argparse.ArgumentParser, args: argparse.Namespace,
                     *names: str, folder: str | None = None, option: str = "--out") -> None:
    """A usage error (``parser.error``) naming the first of ``names`` (file names in
    ``folder``, default ``args.out``) that exists, unless ``--overwrite`` was given;
    ``option`` is the flag that chose ``folder``, which the error suggests changing.
    Scripts call it before any work, so that a rerun into a folder of earlier records
    (``out/benchmarks`` by default) neither replaces them unasked nor finds out only after
    the run."""
    if args.overwrite:
        return
    for name in names:
        path = os.path.join(args.out if folder is None else folder, name)
        if os.path.exists(path):
            parser.error(f"{path} exists; pass --overwrite to replace it, or choose another "
                         f"{option}")


def add_model_arguments(parser: argparse.ArgumentParser, *, level: str, data_help: str,
                        target_help: str, checkpoint_help: str) -> None:
    """``--checkpoint`` (a pretraining run), ``--data`` (a dataset root), ``--domain``
    (default speed), ``--level`` (default ``level``) and ``--target`` (a few-shot config
    name, default empty), which :func:`load_dataset_of` and :func:`load_checkpoint` read."""
    from experts.suite import LEVELS

    parser.add_argument("--checkpoint", required=True, help=checkpoint_help)
    parser.add_argument("--data", required=True, help=data_help)
    parser.add_argument("--domain", default="speed", help="default %(default)s")
    parser.add_argument("--level", default=level, choices=LEVELS, help="default %(default)s")
    parser.add_argument("--target", default="", help=target_help)


def load_dataset_of(parser: argparse.ArgumentParser, args: argparse.Namespace, split: str,
                    target=None):
    """The Trajectories of ``args``' domain and level in split ``split`` (``target``: the
    few-shot config's name); a usage error naming the options for a missing dataset or an
    unknown target."""
    from experts.manifest import load_dataset

    try:
        return load_dataset(args.data, args.domain, args.level, split, target)
    except (FileNotFoundError, ValueError, KeyError) as e:
        parser.error(f"--data {args.data!r} / --domain / --level / --target: {e}")


def load_checkpoint(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """(method, params, meta) of ``--checkpoint``'s latest checkpoint
    (``train.pretrain.load_pretrained``), params holding the seeds pretrained on
    ``--domain`` / ``--level``'s training set: a run of several datasets (Table 2's
    pretraining of each level, dataset-major) keeps that dataset's seeds, found by the
    files its checkpoint records. A usage error naming the option if the checkpoint is
    missing, fails its checks, or holds no run of that training set."""
    import jax

    from experts.manifest import dataset_path
    from train.pretrain import load_pretrained

    try:
        method, params, meta = load_pretrained(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        parser.error(f"--checkpoint {args.checkpoint!r}: {e}")
    datasets = int(meta.get("datasets", 1))
    if datasets == 1:
        return method, params, meta
    files = list(meta.get("data") or {})
    want = dataset_path(args.domain, args.level, "train")
    if len(files) != datasets or want not in files:
        parser.error(f"--checkpoint {args.checkpoint!r} holds runs of {datasets} datasets "
                     f"({', '.join(files) or 'not named in its record'}), none of them "
                     f"{want} (--domain {args.domain} --level {args.level})")
    seeds = jax.tree.leaves(params)[0].shape[0] // datasets
    i = files.index(want)
    return method, jax.tree.map(lambda x: x[i * seeds:(i + 1) * seeds], params), meta


def publish(out: str, name: str, record: dict, lines: list[str]) -> None:
    """Writes ``out/name.json`` (``record``) and ``out/name.md`` (``lines``, one per line),
    creating ``out`` if needed, and prints the table."""
    from duskill_base.files import write_json, write_text

    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, f"{name}.json"), record)
    text = "\n".join(lines) + "\n"
    write_text(os.path.join(out, f"{name}.md"), text)
    print(text, end="")
