"""The student's diagnosis before / after, from `rapid diagnose student` outputs (diagnose.json, loss_floors.json).

    python results/student/before_after.py LABEL=DIR [LABEL=DIR ...] > table.md

Every DIR holds one run of `rapid diagnose student` on the same scenes (same split, --per-type, --max-scenarios,
--seed), so rows pair scene by scene. Prints, per run and NFE: roughness of the candidates and of the pick, the
open-loop PDM score of the candidates (= the expected score of a K = 1 readout) and of the pick, comfort, and the
paired difference of the candidates' score to the teacher's on the same scenes (mean ± SE); then each distillation
loss beside its floor.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

TEACHER = "teacher K=32 T=0.5"


def _mean_se(values: Sequence[float]) -> Tuple[float, float]:
    n = len(values)
    m = sum(values) / n
    var = sum((v - m) ** 2 for v in values) / max(n - 1, 1)
    return m, math.sqrt(var / n)


def _cell(values: Sequence[float], digits: int = 3) -> str:
    m, se = _mean_se(values)
    return f"{m:.{digits}f} ± {se:.{digits}f}"


def _column(rows: Sequence[Dict[str, float]], key: str) -> List[float]:
    """One value per scene, in scenario-token order (the pairing key across samplers and runs)."""
    return [float(r[key]) for r in sorted(rows, key=lambda r: r["scenario_token"])]


def sampler_table(runs: Sequence[Tuple[str, Path]]) -> str:
    lines = ["| run | sampler | roughness (m/s²) | roughness of pick | PDM of candidates (K = 1) | − teacher (paired) "
             "| PDM of pick | comfort of candidates | moved NFE 1 → n (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, folder in runs:
        d = json.loads((folder / "diagnose.json").read_text())
        teacher = _column(d["rows"][TEACHER], "score_mean")
        for name, rows in d["rows"].items():
            rough = _cell(_column(rows, "roughness_mps2"), 2)
            rough_pick = _cell(_column(rows, "roughness_chosen_mps2"), 2) if name.startswith("RAPiD") else "—"
            score = _column(rows, "score_mean")
            diff = "—" if name in ("expert", TEACHER) else _cell([a - b for a, b in zip(score, teacher)])
            pick = _cell(_column(rows, "score_chosen")) if name.startswith("RAPiD") else "—"
            moved = _cell(_column(rows, "moved_m")) if rows[0].get("moved_m") is not None else "—"
            lines.append(f"| {label} | {name} | {rough} | {rough_pick} | {_cell(score)} | {diff} | {pick} "
                         f"| {_cell(_column(rows, 'comfort_mean'))} | {moved} |")
    return "\n".join(lines)


def floor_table(runs: Sequence[Tuple[str, Path]]) -> str:
    lines = ["| run | term | loss | noise floor | loss / floor |", "|---|---|---|---|---|"]
    for label, folder in runs:
        path = folder / "loss_floors.json"
        if not path.exists():
            continue
        fit = json.loads(path.read_text())["fit"]
        for term, v in fit.items():
            lines.append(f"| {label} | {term} | {v['loss']:.4f} ± {v['loss_se']:.4f} | {v['floor']:.4f} ± "
                         f"{v['floor_se']:.4f} | {v['ratio']:.3f} |")
    return "\n".join(lines)


def main(argv: Sequence[str]) -> None:
    runs = []
    for arg in argv:
        label, _, folder = arg.partition("=")
        runs.append((label, Path(folder)))
    print(sampler_table(runs))
    print()
    print(floor_table(runs))


if __name__ == "__main__":
    main(sys.argv[1:])
