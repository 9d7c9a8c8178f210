"""The shared tail of the benchmark scripts: the JSON record and the Markdown table of a
run, written atomically into the output folder, and the table printed."""

from __future__ import annotations

import os

from experts.dataset_format import write_json, write_text


def publish(out: str, name: str, record: dict, lines: list[str]) -> None:
    """Writes ``out/name.json`` (``record``) and ``out/name.md`` (``lines``, one per line),
    creating ``out`` if needed, and prints the table."""
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, f"{name}.json"), record)
    text = "\n".join(lines) + "\n"
    write_text(os.path.join(out, f"{name}.md"), text)
    print(text, end="")
