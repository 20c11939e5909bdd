"""The five-town teacher's training curve across its CPU runs: val loss and ego ADE against cumulative hours.

    python results/world/teacher_large/curve.py RUN4_HISTORY [OUT_PNG]

Run 3 (`history.json` beside this script: 1,200 steps from scratch) and each continuation (`rapid train-teacher
--init-checkpoint`, `recipes/synthetic-large/teacher-continue.yaml`) record their own steps and hours from 0; this
adds each run's end to the next one's. The continuation validates on a val cache built with the time-bin stride (a
tenth of run 3's val steps), so its curve is on another sample of the same val split: the join is marked.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def joined(*histories: dict) -> list:
    """[(run, cumulative step, cumulative hours, val loss, val ADE)] over the runs in order."""
    rows, step0, hours0 = [], 0, 0.0
    for run, h in enumerate(histories):
        evals = h["evals"]
        for e in evals:
            rows.append((run, step0 + e["step"], hours0 + e["hours"], e["val_loss"], e["val_ade"]))
        if evals:
            step0, hours0 = step0 + evals[-1]["step"], hours0 + evals[-1]["hours"]
    return rows


def main() -> None:
    run3 = json.loads((HERE / "history.json").read_text())
    later = [json.loads(Path(p).read_text()) for p in sys.argv[1:2]]
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else HERE / "loss_curve_all_runs.png"
    rows = joined(run3, *later)
    print("| run | step | hours | val loss | ego ADE (m) |\n|---|---|---|---|---|")
    for run, step, hours, loss, ade in rows:
        print(f"| {run + 3} | {step:,} | {hours:.2f} | {loss:.3f} | {ade:.2f} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for run in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == run]
        label = "run 3 (from scratch)" if run == 0 else f"run {run + 3} (continued; val cache with time-bin stride)"
        a.plot([r[2] for r in mine], [r[3] for r in mine], "o-", label=label)
        b.plot([r[2] for r in mine], [r[4] for r in mine], "o-", label=label)
    a.set(xlabel="training hours (one CPU thread)", ylabel="val loss", yscale="log", title="val loss")
    b.set(xlabel="training hours (one CPU thread)", ylabel="ego ADE (m)", title="val ego ADE, one sample")
    b.axhline(2.0, color="grey", linestyle="--", linewidth=0.8, label="issue target 2.0 m")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
