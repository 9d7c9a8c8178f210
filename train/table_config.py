"""What a few-shot table run computes (:class:`TableConfig`) and the method configs it
computes them under: ``--config METHOD.FIELD=VALUE`` items and the diffusion decoders'
sampler (``--sample-steps``), both read into ``TableConfig.method_overrides``."""

from __future__ import annotations

import dataclasses
from typing import Optional

from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import make_method, method_names
from envs.tasks import DOMAINS, parse_domain
from experts import suite


def check_selection(owner: str, methods, domains, levels) -> None:
    """A table's selection of methods, domains and levels, checked.

    Raises:
      ValueError: an unknown method, domain or level (named), or an empty selection
        (``owner``, the config's name, in the message).
    """
    known = method_names()
    for m in methods:
        if m.lower() not in known:
            raise ValueError(f"unknown method {m!r}; known: {', '.join(known)}")
    for d in domains:
        parse_domain(d)
    for lv in levels:
        suite.parse_level(lv)
    if not (methods and domains and levels):
        raise ValueError(f"{owner} needs at least one method, domain and level")


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """What a table run computes. Defaults: the paper's protocol (3 seeds, 1e5 steps)."""

    data: str  # dataset root (``duskill-mjx datasets``)
    out: str  # output folder: cells/, models/, table files
    methods: tuple[str, ...] = ("duskill",)
    domains: tuple[str, ...] = DOMAINS
    levels: tuple[str, ...] = suite.LEVELS
    seeds: int = 3  # paper: 3 random seeds
    episodes: int = 10  # ours: evaluation episodes per (target, seed): 30 per cell and seed
    pretrain_steps: Optional[int] = None  # None: the method's num_steps (paper: 1e5)
    chunk: int = 5000  # pretraining steps per jitted chunk (logging at its edges)
    fewshot: FewShotConfig = FewShotConfig()
    max_steps: Optional[int] = None  # evaluation episode cap; None: the env's 3000
    seed: int = 0
    method_overrides: tuple = ()  # ((method, {factory kwargs}), ...), e.g. a config
    embeddings: bool = True  # DuSkill: embedding figure + probes per non-source cell

    def __post_init__(self):
        check_selection("TableConfig", self.methods, self.domains, self.levels)
        for name in ("seeds", "episodes", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"TableConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.pretrain_steps is not None and self.pretrain_steps < 1:
            raise ValueError(f"TableConfig.pretrain_steps must be >= 1, got "
                             f"{self.pretrain_steps}")


def parse_config_overrides(items, methods) -> tuple:
    """((method, {"config": config}), ...) from ``--config METHOD.FIELD=VALUE`` items, each
    method's paper config with the fields replaced (and validated by its __post_init__).
    A value is read as the field's current type (int, float, bool, str); "none" gives None.

    Raises:
      ValueError: an item not METHOD.FIELD=VALUE, a method not in ``methods``, a field its
        config lacks, a value of the wrong type, or one the config refuses.
    """
    names = {m.lower() for m in methods}
    bases, fields = {}, {}  # method -> its paper config, method -> {field: value}
    for item in items or ():
        target, eq, text = item.partition("=")
        method, dot, field = target.strip().lower().rpartition(".")
        text = text.strip()
        if not (eq and dot and method and field and text):
            raise ValueError(f"--config {item!r}: expected METHOD.FIELD=VALUE")
        if method not in names:
            raise ValueError(f"--config {item!r}: method {method!r} is not among --methods "
                             f"({', '.join(sorted(names))})")
        if method not in bases:
            bases[method] = make_method(method).config
        base = bases[method]
        known = {f.name for f in dataclasses.fields(base)}
        if field not in known:
            raise ValueError(f"--config {item!r}: {type(base).__name__} has no field {field!r}; "
                             f"known: {', '.join(sorted(known))}")
        if field in fields.setdefault(method, {}):
            raise ValueError(f"--config: {method}.{field} is given twice")
        current = getattr(base, field)
        try:
            if text.lower() == "none":
                value = None
            elif isinstance(current, bool):
                if text.lower() not in ("true", "false"):
                    raise ValueError
                value = text.lower() == "true"
            elif isinstance(current, int) or current is None:
                value = int(text)
            elif isinstance(current, float):
                value = float(text)
            else:
                value = text
        except ValueError:
            kind = "true or false" if isinstance(current, bool) else type(
                current).__name__ if current is not None else "an int or none"
            raise ValueError(f"--config {item!r}: {field} takes {kind}") from None
        fields[method][field] = value
    out = []
    for method, changes in fields.items():
        try:
            config = dataclasses.replace(bases[method], **changes)
        except ValueError as e:
            raise ValueError(f"--config for {method}: {e}") from None
        out.append((method, {"config": config}))
    return tuple(out)


def sampler_items(methods, steps: Optional[int]) -> list[str]:
    """``--config`` items that set ``sample_steps`` = ``steps`` for every method of
    ``methods`` whose config has that field (the diffusion decoders'); none for ``steps``
    None. Being a config field, the sampler is recorded in the cells (a cached cell of
    another sampler is refused), while :func:`train.cells.pretrain_identity` ignores it.

    Raises:
      ValueError: ``steps`` < 1, or no method of ``methods`` samples a diffusion decoder.
    """
    if steps is None:
        return []
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"--sample-steps must be an int >= 1, got {steps!r}")
    takers = [m for m in methods
              if "sample_steps" in {f.name for f in dataclasses.fields(make_method(m).config)}]
    if not takers:
        raise ValueError(f"--sample-steps {steps}: none of the methods ({', '.join(methods)}) "
                         "has a diffusion decoder (those that do: duskill, du, hdu)")
    return [f"{m.lower()}.sample_steps={steps}" for m in takers]


def table_method(cfg: TableConfig, name: str):
    """Method ``name`` as the table run ``cfg`` computes it (its ``method_overrides``)."""
    overrides = {m.lower(): kw for m, kw in cfg.method_overrides}.get(name.lower(), {})
    return make_method(name, **overrides)


__all__ = ["TableConfig", "check_selection", "parse_config_overrides", "sampler_items",
           "table_method"]
