"""Every named preset of the project, defined here once: the table presets ("paper",
"cpu") and the online preset ("tiny").

A preset is a function of nothing (or of the method names it is for) that returns typed
configs; the CLI's ``--preset`` / ``--tiny`` flags and :mod:`train.reproduce` read them
from here.
"""

from __future__ import annotations

import dataclasses

from duskill_mjx.fewshot import FewShotConfig
from duskill_mjx.methods import make_method
from train.table_config import TableConfig

# ---- tables: Table 1, Table 3 and the few-shot curve -------------------------------------

# The table presets (``duskill-mjx reproduce --preset``): "paper", the paper's protocol on
# a GPU; "cpu", tiny networks and budgets on speed Source / Level 3 (a smoke test, not a
# result).
TABLE_PRESETS = ("paper", "cpu")

# ``reproduce --preset cpu``'s Table 2: the online "tiny" preset on one target per level,
# 2 seeds.
CPU_TABLE2 = dict(targets_per_level=1, seeds=2)


def small_method_config(name: str):
    """Method ``name``'s config shrunk for a CPU try (the scene's sizes kept)."""
    cfg = make_method(name).config
    fields = {f.name for f in dataclasses.fields(cfg)}
    small = dict(hidden=32, depth=2, latent_rho=8, latent_sigma=8, latent=8,
                 diffusion_steps=10, batch_size=32, distance_dim=8, bank_size=2000)
    return dataclasses.replace(cfg, **{k: v for k, v in small.items() if k in fields})


def check_table_preset(preset: str) -> None:
    """Raises ValueError unless ``preset`` is one of :data:`TABLE_PRESETS`."""
    if preset not in TABLE_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(TABLE_PRESETS)}")


def table_preset(preset: str, data: str, out: str, methods, levels) -> TableConfig:
    """The table run of ``methods`` at ``levels`` under ``preset`` (the "cpu" preset keeps
    the speed domain and the Source and Level-3 levels among ``levels``)."""
    check_table_preset(preset)
    if preset == "paper":
        return TableConfig(data=data, out=out, methods=tuple(methods), levels=tuple(levels))
    return TableConfig(data=data, out=out, methods=tuple(methods), domains=("speed",),
                       levels=tuple(lv for lv in levels if lv in ("source", "level3")),
                       seeds=2, episodes=1, pretrain_steps=200, chunk=100,
                       fewshot=FewShotConfig(steps=50, batch_size=32), max_steps=200,
                       method_overrides=tuple((m, {"config": small_method_config(m)})
                                              for m in methods),
                       embeddings=False)


def curve_shots(preset: str, shots) -> tuple[int, ...]:
    """The few-shot curve's trajectory counts under ``preset`` (the "cpu" preset keeps
    those <= 2)."""
    shots = tuple(int(k) for k in shots)
    if preset == "cpu":
        shots = tuple(k for k in shots if k <= 2) or (1,)
    return shots


# ---- online RL: Table 2 ------------------------------------------------------------------

# Imported here, in this section's own block, so that the table presets above do not
# depend on the online modules.
from duskill_mjx.config import DuSkillConfig  # noqa: E402
from duskill_mjx.methods.bc import BCConfig  # noqa: E402
from duskill_mjx.methods.spirl import SPiRLConfig  # noqa: E402
from duskill_mjx.online_config import OnlineConfig  # noqa: E402
from duskill_mjx.sac import SACConfig  # noqa: E402


def tiny_preset() -> dict:
    """The online "tiny" preset (``online`` / ``table2 --tiny``, ``reproduce --preset cpu``):
    settings small enough for a CPU in a few minutes, a smoke test of the whole path, not
    a result: small networks, 20-step pretraining, 2 envs, 40-step episodes, one target
    per level. Returns Table2Config fields: online, model_configs, pretrain_steps,
    pretrain_chunk and targets_per_level."""
    return dict(
        online=OnlineConfig(total_env_steps=80, num_envs=2, chunk_env_steps=40,
                            updates_per_iteration=2, learning_starts=4, eval_envs=1,
                            max_steps=40, warmup_steps=5,
                            sac=SACConfig(hidden=32, depth=2, batch_size=16)),
        model_configs=(("duskill", DuSkillConfig(hidden=32, depth=2, diffusion_steps=5,
                                                 batch_size=32, latent_rho=8, latent_sigma=8)),
                       ("bc", BCConfig(hidden=32, depth=2, batch_size=32)),
                       ("spirl-c", SPiRLConfig(hidden=32, depth=2, batch_size=32, latent=8))),
        pretrain_steps=20, pretrain_chunk=10, targets_per_level=1)
