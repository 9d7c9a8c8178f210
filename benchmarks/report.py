"""Pieces shared by the benchmark scripts: the check of their count options, the output
folder's options and the refusal to replace its files unasked, and the tail, the JSON
record and the Markdown table of a run written atomically into the output folder and the
table printed."""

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
    ``option`` is the flag that chose ``folder``, which the error suggests changing. Scripts call it before
    any work, so that a rerun into a folder of earlier records (``out/benchmarks`` by
    default) neither replaces them unasked nor finds out only after the run."""
    if args.overwrite:
        return
    for name in names:
        path = os.path.join(args.out if folder is None else folder, name)
        if os.path.exists(path):
            parser.error(f"{path} exists; pass --overwrite to replace it, or choose another "
                         f"{option}")


def publish(out: str, name: str, record: dict, lines: list[str]) -> None:
    """Writes ``out/name.json`` (``record``) and ``out/name.md`` (``lines``, one per line),
    creating ``out`` if needed, and prints the table."""
    from duskill_base.files import write_json, write_text

    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, f"{name}.json"), record)
    text = "\n".join(lines) + "\n"
    write_text(os.path.join(out, f"{name}.md"), text)
    print(text, end="")
