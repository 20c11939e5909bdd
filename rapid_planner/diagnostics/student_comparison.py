"""Several `rapid diagnose student` runs side by side (the report's diagnostics section and
`results/student/before_after.py`).

Every run is one `diagnose.json` (and its `loss_floors.json` when `--cache` was given) on the same scenes (same
split, --per-type, --max-scenarios, --seed), so rows pair scene by scene. Per run and sampler: roughness of the
candidates and of the pick, the open-loop PDM score of the candidates (= the expected score of a K = 1 readout) and
of the pick, comfort, how far NFE n moved from NFE 1, and the paired difference of the candidates' score to the
teacher's on the same scenes (mean ± SE); then each distillation loss beside its noise floor.
"""
from __future__ import annotations

import math
from typing import Any, List, Mapping, Optional, Sequence, Tuple

TEACHER_PREFIX = "teacher "  # the teacher's sampler name in diagnose.json ("teacher K=32 T=0.5")


def mean_se(values: Sequence[float]) -> Tuple[float, float]:
    """Mean and its standard error (ddof 1; 0 for one value)."""
    n = len(values)
    m = sum(values) / n
    var = sum((v - m) ** 2 for v in values) / max(n - 1, 1)
    return m, math.sqrt(var / n)


def _cell(values: Sequence[float], digits: int = 3) -> str:
    m, se = mean_se(values)
    return f"{m:.{digits}f} ± {se:.{digits}f}"


def _column(rows: Sequence[Mapping[str, Any]], key: str) -> List[float]:
    """One value per scene, in scenario-token order (the pairing key across samplers and runs)."""
    return [float(r[key]) for r in sorted(rows, key=lambda r: r["scenario_token"])]


def _teacher_name(diagnosis: Mapping[str, Any]) -> Optional[str]:
    return next((n for n in diagnosis["rows"] if n.startswith(TEACHER_PREFIX)), None)


SAMPLER_HEADER = ["run", "sampler", "scenes", "roughness (m/s²)", "roughness of pick", "PDM of candidates (K = 1)",
                  "− teacher (paired)", "PDM of pick", "comfort of candidates", "moved NFE 1 → n (m)"]


def sampler_rows(runs: Sequence[Tuple[str, Mapping[str, Any]]]) -> List[List[str]]:
    """One row per run and sampler (`SAMPLER_HEADER`) from loaded diagnose.json dicts."""
    out = []
    for label, d in runs:
        teacher = _teacher_name(d)
        teacher_score = _column(d["rows"][teacher], "score_mean") if teacher else None
        for name, rows in d["rows"].items():
            rapid = name.startswith("RAPiD")
            score = _column(rows, "score_mean")
            paired = ("—" if teacher_score is None or name in ("expert", teacher) or len(score) != len(teacher_score)
                      else _cell([a - b for a, b in zip(score, teacher_score)]))
            moved = _cell(_column(rows, "moved_m")) if rows and rows[0].get("moved_m") is not None else "—"
            out.append([label, name, str(len(rows)), _cell(_column(rows, "roughness_mps2"), 2),
                        _cell(_column(rows, "roughness_chosen_mps2"), 2) if rapid else "—", _cell(score), paired,
                        _cell(_column(rows, "score_chosen")) if rapid else "—",
                        _cell(_column(rows, "comfort_mean")), moved])
    return out


FLOOR_HEADER = ["run", "term", "loss", "noise floor", "loss / floor"]


def floor_rows(runs: Sequence[Tuple[str, Mapping[str, Any]]]) -> List[List[str]]:
    """One row per run and distillation loss term (`FLOOR_HEADER`) from loaded loss_floors.json dicts."""
    out = []
    for label, floors in runs:
        for term, v in floors["fit"].items():
            out.append([label, term, f"{v['loss']:.4f} ± {v['loss_se']:.4f}",
                        f"{v['floor']:.4f} ± {v['floor_se']:.4f}", f"{v['ratio']:.3f}"])
    return out


__all__ = ["sampler_rows", "floor_rows", "mean_se", "SAMPLER_HEADER", "FLOOR_HEADER"]
