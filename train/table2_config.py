"""What a Table 2 (or single online) run computes: :class:`Table2Config`, its methods,
levels and targets (:func:`level_targets`) and its sweep's variants
(:func:`sweep_variants`)."""

from __future__ import annotations

import dataclasses
import itertools
from typing import Optional

from duskill_mjx.config import is_positive_int
from duskill_mjx.online_config import OnlineConfig
from duskill_mjx.sac import SWEEPABLE
from experts import suite

RESULT_FORMAT = "duskill-mjx-online-v1"  # a method's record (online/<method>/result.json)

# registry name -> Table 2 column
TABLE2_COLUMNS = {"bc": "BC+SAC", "spirl-c": "SPiRL-c", "duskill": "DuSkill"}
TABLE2_METHODS = ("bc", "spirl-c", "duskill")
TABLE2_LEVELS = ("source", "level3")  # rows: Source, Target (= Level 3)
ROW_NAMES = {"source": "Source", "level3": "Target"}


@dataclasses.dataclass(frozen=True)
class Table2Config:
    """What a Table 2 (or single online) run computes. Defaults: the paper's protocol."""

    data: str  # dataset root (``duskill-mjx datasets``)
    out: str  # output folder
    methods: tuple[str, ...] = TABLE2_METHODS
    levels: tuple[str, ...] = TABLE2_LEVELS
    targets: Optional[tuple[str, ...]] = None  # target config names; None: all few-shot
    #   configurations of each level (Source 3, Level 3 9: 36 runs per method with 3 seeds)
    targets_per_level: Optional[int] = None  # keep the first N targets of each level
    seeds: int = 3  # paper: 3 seeds
    seed: int = 0
    domain: str = "speed"  # paper: Table 2 is the speed domain
    pretrain_steps: Optional[int] = None  # None: the method's num_steps (paper 1e5)
    pretrain_chunk: int = 5000
    models: Optional[str] = None  # a Table-1 output folder whose models/<method>/
    #   <domain>_<level> pretrained parameters are reused instead of pretraining
    model_configs: tuple = ()  # ((method, config), ...) overriding the paper defaults
    online: OnlineConfig = OnlineConfig()
    checkpoint_every: int = 1
    sweep: tuple = ()  # ((SACConfig field of sac.SWEEPABLE, (value, ...)), ...): every
    #   combination of the values runs beside the others, with the same seeds (a variant
    #   sets those fields of online.sac); (): online.sac alone

    def __post_init__(self):
        for m in self.methods:
            if m.lower() not in TABLE2_COLUMNS:
                raise ValueError(f"unknown online method {m!r}; known: "
                                 f"{', '.join(TABLE2_COLUMNS)}")
        for lv in self.levels:
            suite.parse_level(lv)
        if not self.methods or not self.levels:
            raise ValueError("Table2Config needs at least one method and one level")
        for name in ("seeds", "pretrain_chunk", "checkpoint_every"):
            v = getattr(self, name)
            if not is_positive_int(v):
                raise ValueError(f"Table2Config.{name} must be an int >= 1, got {v!r}")
        if self.targets_per_level is not None and self.targets_per_level < 1:
            raise ValueError(f"Table2Config.targets_per_level must be >= 1, got "
                             f"{self.targets_per_level}")
        names = [n for n, _ in self.sweep]
        for n, vals in self.sweep:
            if n not in SWEEPABLE:
                raise ValueError(f"Table2Config.sweep: {n!r} is not a per-run SAC setting; "
                                 f"known: {', '.join(SWEEPABLE)}")
            if not isinstance(vals, tuple) or not vals:
                raise ValueError(f"Table2Config.sweep: {n} needs a non-empty tuple of values, "
                                 f"got {vals!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"Table2Config.sweep names a field twice: {names}")
        sweep_variants(self)  # each combination is a valid SACConfig


def sweep_variants(cfg: Table2Config) -> list[tuple[str, dict]]:
    """(label, {SACConfig field: value}) of every combination of ``cfg.sweep``, the first
    values of every field first; [("", {})] without a sweep.

    Raises:
      ValueError: a combination that is no valid SACConfig (the field is named).
    """
    if not cfg.sweep:
        return [("", {})]
    names = [n for n, _ in cfg.sweep]
    out = []
    for combo in itertools.product(*[vals for _, vals in cfg.sweep]):
        values = dict(zip(names, combo))
        dataclasses.replace(cfg.online.sac, **values)  # validates
        out.append((" ".join(f"{n}={v}" for n, v in values.items()), values))
    return out


def level_targets(cfg: Table2Config) -> dict:
    """level -> the TaskConfigs of its few-shot split that the run uses.

    Raises:
      ValueError: a requested target name that is in none of the levels.
    """
    out = {}
    for lv in cfg.levels:
        ts = list(suite.configs(lv, "fewshot"))
        if cfg.targets is not None:
            ts = [t for t in ts if t.name in cfg.targets]
        out[lv] = ts[:cfg.targets_per_level] if cfg.targets_per_level else ts
    if cfg.targets is not None:
        known = {t.name for ts in out.values() for t in ts}
        missing = [t for t in cfg.targets if t not in known]
        if missing:
            raise ValueError(f"targets {missing} are not few-shot configs of levels "
                             f"{list(cfg.levels)}")
    for lv, ts in out.items():
        if not ts:
            raise ValueError(f"level {lv!r} has no target left to run")
    return out


__all__ = ["RESULT_FORMAT", "ROW_NAMES", "TABLE2_COLUMNS", "TABLE2_LEVELS", "TABLE2_METHODS",
           "Table2Config", "level_targets", "sweep_variants"]
