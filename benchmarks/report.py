"""Pieces shared by the benchmark scripts: the check of their count options, and the tail,
the JSON record and the Markdown table of a run written atomically into the output
folder and the table printed."""

from __future__ import annotations

import argparse
import os

from experts.dataset_format import write_json, write_text


def require_positive(parser: argparse.ArgumentParser, args: argparse.Namespace,
                     *names: str) -> None:
    """A usage error (``parser.error``) naming the first of ``names`` (argparse dests) whose
    value is below 1."""
    for name in names:
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")


def publish(out: str, name: str, record: dict, lines: list[str]) -> None:
    """Writes ``out/name.json`` (``record``) and ``out/name.md`` (``lines``, one per line),
    creating ``out`` if needed, and prints the table."""
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, f"{name}.json"), record)
    text = "\n".join(lines) + "\n"
    write_text(os.path.join(out, f"{name}.md"), text)
    print(text, end="")
