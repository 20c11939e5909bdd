"""The student's diagnosis before / after, from `rapid diagnose student` outputs (diagnose.json, loss_floors.json).

    python results/student/before_after.py LABEL=DIR [LABEL=DIR ...] > table.md

The tables are `rapid_planner.diagnostics.student_comparison`'s (the same as the report's diagnostics section).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

from rapid_planner.diagnostics import student_comparison as sc
from rapid_planner.markdown import table


def main(argv: Sequence[str]) -> None:
    runs = [(label, Path(folder)) for label, _, folder in (arg.partition("=") for arg in argv)]
    print("\n".join(table(sc.SAMPLER_HEADER, sc.sampler_rows(
        [(label, json.loads((f / "diagnose.json").read_text())) for label, f in runs]))))
    print()
    print("\n".join(table(sc.FLOOR_HEADER, sc.floor_rows(
        [(label, json.loads((f / "loss_floors.json").read_text())) for label, f in runs
         if (f / "loss_floors.json").exists()]))))


if __name__ == "__main__":
    main(sys.argv[1:])
