"""Every named preset of the project, defined here once: the table presets ("paper",
"cpu"), the online presets ("tiny") and the SAC presets ("paper", "awac").

A preset is a function of nothing (or of the method names it is for) that returns typed
configs; the CLI's ``--preset`` / ``--sac-preset`` flags and :mod:`train.reproduce` read
them from here.
"""

from __future__ import annotations

# ---- tables: Table 1, Table 3 and the few-shot curve -------------------------------------


# ---- online RL: Table 2 and SAC ----------------------------------------------------------
