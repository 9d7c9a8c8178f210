"""The paper's published numbers (mean, std over 3 seeds), for the tables we print beside
ours. Source: ../shared/reference/duskill_paper.tex, Tables 1 (few-shot imitation), 2
(online RL, speed domain) and 3 (ablations, Level 3). Keys are our method names."""

from __future__ import annotations

LEVELS = ("source", "level1", "level2", "level3")

# Table 1: method -> domain -> (Source, Level 1, Level 2, Level 3) of (mean, std).
TABLE1 = {
    "bc": {
        "speed": ((2.66, 0.73), (2.71, 0.28), (2.62, 0.54), (2.22, 0.23)),
        "energy": ((1.49, 0.35), (1.26, 0.32), (0.90, 0.15), (0.53, 0.09)),
        "wind": ((3.32, 0.41), (2.99, 0.52), (2.19, 0.42), (2.41, 0.45)),
    },
    "spirl*": {
        "speed": ((2.16, 0.63), (1.83, 0.50), (2.16, 0.62), (2.22, 0.49)),
        "energy": ((0.67, 0.07), (0.56, 0.07), (0.47, 0.08), (1.69, 0.25)),
        "wind": ((3.78, 0.10), (3.14, 0.54), (2.62, 0.33), (2.63, 0.46)),
    },
    "spirl-c": {
        "speed": ((3.62, 0.35), (3.41, 0.50), (3.33, 0.44), (2.87, 0.47)),
        "energy": ((2.83, 0.39), (1.90, 0.45), (1.77, 0.26), (0.89, 0.18)),
        "wind": ((2.83, 0.39), (1.90, 0.45), (1.77, 0.26), (0.89, 0.18)),
    },
    "spirl-c*": {
        "speed": ((3.72, 0.19), (3.51, 0.25), (3.24, 0.23), (3.12, 0.22)),
        "energy": ((1.60, 0.33), (1.19, 0.13), (0.91, 0.19), (2.02, 0.24)),
        "wind": ((3.92, 0.10), (3.71, 0.29), (3.24, 0.24), (3.04, 0.29)),
    },
    "fist*": {
        "speed": ((3.98, 0.01), (3.86, 0.05), (3.51, 0.12), (3.28, 0.19)),
        "energy": ((3.08, 0.19), (2.53, 0.25), (1.85, 0.34), (1.04, 0.20)),
        "wind": ((4.00, 0.00), (3.89, 0.15), (3.24, 0.24), (3.04, 0.29)),
    },
    "duskill": {
        "speed": ((3.99, 0.00), (3.92, 0.07), (3.83, 0.06), (3.81, 0.06)),
        "energy": ((3.85, 0.08), (3.87, 0.09), (3.71, 0.10), (3.67, 0.14)),
        "wind": ((3.98, 0.02), (3.78, 0.13), (3.48, 0.21), (3.44, 0.18)),
    },
}

# Table 3 (Level 3): method -> domain -> (mean, std).
TABLE3 = {
    "du": {"speed": (3.59, 0.19), "energy": (3.16, 0.35), "wind": (3.19, 0.17)},
    "hdu": {"speed": (3.49, 0.68), "energy": (3.39, 0.36), "wind": (3.08, 0.36)},
    "duskill": {"speed": (3.81, 0.06), "energy": (3.67, 0.14), "wind": (3.44, 0.18)},
}

# Table 2 (speed domain): method -> (Source, Target) of (mean, std).
TABLE2 = {
    "bc+sac": ((0.00, 0.00), (0.00, 0.00)),
    "spirl-c": ((4.00, 0.00), (0.36, 0.02)),
    "duskill": ((4.00, 0.00), (3.32, 0.20)),
}


def table1(method: str, domain: str, level: str):
    """(mean, std) of the paper's Table 1 cell, or None where the paper has no column."""
    row = TABLE1.get(method, {}).get(domain)
    return None if row is None else row[LEVELS.index(level)]


def fewshot(method: str, domain: str, level: str):
    """(mean, std) of the paper's few-shot cell from Table 1, else Table 3 (Level 3 only)."""
    cell = table1(method, domain, level)
    if cell is None and level == "level3":
        cell = TABLE3.get(method, {}).get(domain)
    return cell
