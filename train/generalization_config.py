"""What a generalization run computes (:class:`GeneralizationConfig`, the
``duskill-mjx generalization`` flags) and where it keeps it: the held-out targets'
demonstrations in ``OUT/heldout/`` (a dataset root), one record per (method, domain) in
``OUT/records/<method>/<domain>.json``, the report files in ``OUT``
(:mod:`train.generalization`, :mod:`train.generalization_report`)."""

from __future__ import annotations

import dataclasses
import itertools
import os

from duskill_mjx.methods import TABLE1_METHODS
from envs.tasks import DOMAINS, NUM_STAGES, parse_omega
from experts import suite
from experts.heldout import heldout_targets, parse_orders
from train.table_config import check_selection

RECORD_FORMAT = "duskill-mjx-generalization-v1"
SHIFT_OMEGAS: tuple[float, ...] = tuple(0.5 * i for i in range(17))  # 0, 0.5, ..., 8


@dataclasses.dataclass(frozen=True)
class GeneralizationConfig:
    """What a generalization run computes. Table 1's own settings come from its cells."""

    table1: str  # a Table-1 run's output folder (its cells/ and models/)
    data: str  # the dataset root that Table 1 ran on
    out: str  # output folder: heldout/ (the demonstrations), records/, the report files
    methods: tuple[str, ...] = TABLE1_METHODS
    domains: tuple[str, ...] = DOMAINS
    levels: tuple[str, ...] = suite.LEVELS  # the levels of the held-out targets
    orders: tuple[str, ...] | None = None  # held-out orders; None: all 15
    demos_per_target: int = 3  # expert demonstrations per held-out target (the suite's 3)
    demo_spares: int = 1  # extra expert episodes per target in the first round
    demo_seed: int = 0  # the demonstrations' seed (SuiteRequest.seed)
    demo_max_steps: int | None = None  # expert episode cap; None: the env's
    shift_level: str = "source"
    shift_targets: int | None = None  # the first N of the level's targets; None: all
    shift_stages: tuple[int, ...] = (1, 2, 3, 4)  # each swept on its own
    shift_omegas: tuple[float, ...] = SHIFT_OMEGAS

    def __post_init__(self):
        check_selection("GeneralizationConfig", self.methods, self.domains, self.levels)
        suite.parse_level(self.shift_level)
        parse_orders(self.orders)
        for name, low in (("demos_per_target", 1), ("demo_spares", 0), ("demo_seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not low <= v < 2**31:
                raise ValueError(f"GeneralizationConfig.{name} must be an int >= {low}, got {v!r}")
        n = len(suite.configs(self.shift_level, "fewshot"))
        if self.shift_targets is not None and (
                isinstance(self.shift_targets, bool) or not isinstance(self.shift_targets, int)
                or not 1 <= self.shift_targets <= n):
            raise ValueError(f"GeneralizationConfig.shift_targets must be in [1, {n}] (the "
                             f"{self.shift_level} level has {n} targets), got "
                             f"{self.shift_targets!r}")
        stages = self.shift_stages
        if not stages or len(set(stages)) != len(stages) or any(
                isinstance(s, bool) or s not in range(1, NUM_STAGES + 1) for s in stages):
            raise ValueError(f"GeneralizationConfig.shift_stages must be distinct stages of "
                             f"1..{NUM_STAGES}, got {stages!r}")
        for w in self.shift_omegas:
            parse_omega(w)  # ValueError outside [0, 8]
        w = list(self.shift_omegas)
        if len(w) < 2 or any(b <= a for a, b in itertools.pairwise(w)):
            raise ValueError(f"GeneralizationConfig.shift_omegas must be 2 or more increasing "
                             f"omegas, got {self.shift_omegas!r}")
        for t in shift_configs(self):
            for s in stages:
                if float(t.omega[s - 1]) not in [float(v) for v in w]:
                    raise ValueError(f"GeneralizationConfig.shift_omegas must hold the target's "
                                     f"own omega {t.omega[s - 1]:g} of stage {s} ({t.name})")


def needed_levels(cfg: GeneralizationConfig) -> tuple[str, ...]:
    """The Table-1 levels a run reads: the held-out targets' and the shift's."""
    return tuple(lv for lv in suite.LEVELS if lv in cfg.levels or lv == cfg.shift_level)


def shift_configs(cfg: GeneralizationConfig) -> tuple[suite.TaskConfig, ...]:
    """The Table-1 targets whose few-shot policies the shift part sweeps."""
    targets = suite.configs(cfg.shift_level, "fewshot")
    return targets[:cfg.shift_targets or len(targets)]


def heldout_root(cfg: GeneralizationConfig) -> str:
    return os.path.join(cfg.out, "heldout")


def record_path(out: str, method: str, domain: str) -> str:
    return os.path.join(out, "records", method.lower(), f"{domain}.json")


def demo_targets(cfg: GeneralizationConfig) -> dict[str, tuple[suite.TaskConfig, ...]]:
    """{level: its held-out targets, every kind, in :data:`experts.heldout.KINDS` order}."""
    return {lv: tuple(t for ts in heldout_targets(lv, cfg.orders).values() for t in ts)
            for lv in cfg.levels}


__all__ = [
    "RECORD_FORMAT",
    "SHIFT_OMEGAS",
    "GeneralizationConfig",
    "demo_targets",
    "heldout_root",
    "needed_levels",
    "record_path",
    "shift_configs",
]
