"""The paper's dataset suite (Appendix "Expert Datasets"): configurations per level.

Each level lists source configurations (training sets: 20 expert trajectories each)
and target configurations (few-shot sets: 3 trajectories each, used one at a time).
A configuration is a sequence and one omega per stage. The same table serves all
three domain types. Typos of the appendix (". " for ", ") are read as separators.
"""

from __future__ import annotations

import dataclasses

from envs.tasks import parse_omega, parse_sequence

LEVELS: tuple[str, ...] = ("source", "level1", "level2", "level3")

# sequence -> omegas, transcribed from the appendix.
_TABLE: dict[str, dict[str, dict[str, tuple[str, ...]]]] = {
    "source": {
        "train": {
            "puck-door-button-drawer": ("4-4-4-4",),
            "puck-drawer-door-button": ("4-4-4-4",),
            "drawer-puck-door-button": ("4-4-4-4",),
            "drawer-door-puck-button": ("4-4-4-4",),
            "button-puck-door-drawer": ("4-4-4-4",),
            "button-door-puck-drawer": ("4-4-4-4",),
        },
        "fewshot": {
            "puck-button-drawer-door": ("4-4-4-4",),
            "drawer-puck-button-door": ("4-4-4-4",),
            "button-drawer-puck-door": ("4-4-4-4",),
        },
    },
    "level1": {
        "train": {
            "puck-door-button-drawer": ("2-6-2-6",),
            "puck-drawer-door-button": ("6-6-2-2",),
            "drawer-puck-door-button": ("6-2-2-2",),
            "drawer-door-puck-button": ("6-6-6-2",),
            "button-puck-door-drawer": ("2-6-2-6",),
            "button-door-puck-drawer": ("2-6-2-6",),
        },
        "fewshot": {
            "puck-button-drawer-door": ("2-6-6-2",),
            "drawer-puck-button-door": ("2-2-2-2",),
            "button-drawer-puck-door": ("6-6-6-6",),
        },
    },
    "level2": {
        "train": {
            "puck-door-button-drawer": ("2-0-6-6", "4-4-2-0"),
            "puck-drawer-door-button": ("4-2-0-0", "6-8-8-6"),
            "drawer-puck-door-button": ("2-2-0-0", "8-4-8-6"),
            "drawer-door-puck-button": ("6-0-2-0", "2-4-6-2"),
            "button-puck-door-drawer": ("6-6-8-6", "0-4-4-2"),
            "button-door-puck-drawer": ("2-8-6-8", "6-0-4-6"),
        },
        "fewshot": {
            "puck-button-drawer-door": ("0-8-0-2", "8-8-4-6", "8-4-4-2"),
            "drawer-puck-button-door": ("0-8-4-2", "4-8-4-6", "4-0-6-8"),
            "button-drawer-puck-door": ("4-0-8-2", "8-4-8-6", "8-0-8-4"),
        },
    },
    "level3": {
        "train": {
            "puck-door-button-drawer": ("2-0-2-6", "6-4-0-8"),
            "puck-drawer-door-button": ("6-6-0-2", "2-8-8-0"),
            "drawer-puck-door-button": ("6-2-8-0", "8-6-0-2"),
            "drawer-door-puck-button": ("8-0-2-0", "6-4-6-2"),
            "button-puck-door-drawer": ("2-6-8-6", "0-2-4-8"),
            "button-door-puck-drawer": ("2-8-6-8", "0-0-2-6"),
        },
        "fewshot": {
            "puck-button-drawer-door": ("0-6-2-2", "4-8-0-6", "8-4-6-6"),
            "drawer-puck-button-door": ("2-0-6-6", "4-8-8-2", "0-4-4-6"),
            "button-drawer-puck-door": ("4-2-0-2", "6-0-8-6", "8-4-4-2"),
        },
    },
}

SPLITS: tuple[str, ...] = ("train", "fewshot")
TRAJECTORIES_PER_CONFIG = {"train": 20, "fewshot": 3}


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """One (sequence, omega per stage) configuration of the suite."""

    sequence: str
    omega: tuple[float, float, float, float]

    @property
    def name(self) -> str:
        """File-safe name, e.g. ``puck-button-drawer-door_0-8-0-2``."""
        return f"{self.sequence}_{'-'.join(f'{o:g}' for o in self.omega)}"


def parse_level(level: str) -> str:
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; known levels: {', '.join(LEVELS)}")
    return level


def parse_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known splits: {', '.join(SPLITS)}")
    return split


def configs(level: str, split: str) -> tuple[TaskConfig, ...]:
    """The configurations of a level's training ('train') or few-shot ('fewshot') sets."""
    table = _TABLE[parse_level(level)][parse_split(split)]
    out = []
    for seq, omegas in table.items():
        parse_sequence(seq)
        for om in omegas:
            out.append(TaskConfig(seq, tuple(parse_omega(om))))
    return tuple(out)


def all_sequences() -> tuple[str, ...]:
    """Every sequence the appendix names (source and target), in table order."""
    seen: dict[str, None] = {}
    for level in LEVELS:
        for split in SPLITS:
            for c in configs(level, split):
                seen.setdefault(c.sequence)
    return tuple(seen)
