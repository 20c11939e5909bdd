"""Stop 36 (issue 18): which within-state diagnostic predicts how a critic drives?

Every critic of stops 32-35 that was run closed loop on the standard set (423 scenarios, seed 0) is diagnosed on the
same 48 held-out val scenes against three targets: the open-loop PDM score (the issue's), the hindsight score and
each plan's closed-loop outcome (`rapid diagnose critic --outcomes`, the outcomes simulated once). PDM selection and
random-of-32 join as two more pickers (PDM selection's figures are the open-loop score's own; random closes 0 % of
every gap by definition and its Spearman is 0 in expectation). For each diagnostic the script reports its value per
picker beside the picker's CLS, and the rank correlation across pickers, and plots them.

    python results/critic/five-town-v8/validate.py --outcomes runs/critic-v8/diagnose-shipped-cl-log/outcomes-log.json \
        --agents log --out results/critic/five-town-v8/validate-log [--runs runs/critic-v8]

Run from the repository root, with data/large-val and the critics under runs/ (results/critic/five-town-v4 … v7).
"""
from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd

from rapid_planner.rank_correlation import spearman

SIM = Path("results/standard/sim")
CRITICS = {  # name → (critic file, closed-loop folder stem of results/standard/sim/<stem>-<agents>-s0)
    "shipped (stop 32)": ("checkpoints/synthetic-large/critic.pt", "rapid-large-inter128"),
    "interaction critic, 64 buffer scenarios (stop 32)": ("runs/critic-v4/critic-i-w4/critic.pt", "rapid-large-inter"),
    "ranking critic (stop 33)": ("runs/critic-v5/critic-rank-ego-se8/critic.pt", "rapid-large-rank"),
    "sub-score heads, pdm (stop 35)": ("runs/critic-v7/critic-pdm/critic.pt", "rapid-large-pdmheads"),
    "sub-score heads, q (stop 35)": ("runs/critic-v7/critic-pdm-q/critic.pt", "rapid-large-heads-q"),
    "sub-score heads, multipliers x q (stop 35)": ("runs/critic-v7/critic-pdm-multipliers_x_q/critic.pt",
                                                  "rapid-large-heads-multipliers_x_q"),
}
OTHER_RUNS = {"PDM selection": {"log": "rapid-large-pdm-log-s0"},
              "random-of-32": {"log": "rapid-large-random-log", "idm": "rapid-large-random-idm"}}
TARGETS = {"open-loop PDM": None, "hindsight": "hindsight", "closed-loop outcome": "closed_loop"}
DIAGNOSE = ["rapid", "diagnose", "critic", "--checkpoint", "checkpoints/synthetic-large", "--data-root",
            "data/large-val", "--maps-root", "data/large-val/maps", "--split", "val", "--per-type", "4",
            "--max-scenarios", "48", "--no-progress"]


def cls(folder: Path) -> float:
    return float(pd.read_parquet(folder / "results.parquet")["score"].mean()) if folder.is_dir() else float("nan")


def figures(summary: dict, target: str | None, who: str = "critic") -> dict:
    """(Spearman full, Spearman deployed, gap closed) of the critic or of the open-loop PDM score against target."""
    if target is None:
        if who == "pdm":  # the open-loop score against itself
            return {"spearman_full": 1.0, "spearman_deployed": 1.0, "gap_closed": 1.0}
        return {"spearman_full": summary["spearman_full"]["median"],
                "spearman_deployed": summary["spearman_deployed"]["median"], "gap_closed": summary["gap_closed"]}
    t = summary[target]
    pre = "pdm_" if who == "pdm" else ""
    return {"spearman_full": t[f"{pre}spearman_full"]["median"], "spearman_deployed": t[f"{pre}spearman_deployed"][
        "median"], "gap_closed": t["gap_closed_pdm_pick" if who == "pdm" else "gap_closed"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--outcomes", required=True, help="outcomes-AGENTS.json of one --closed-loop diagnose")
    ap.add_argument("--agents", choices=("log", "idm"), required=True, help="the closed loop whose CLS is compared")
    ap.add_argument("--runs", default="runs/critic-v8", help="where the per-critic diagnoses go")
    ap.add_argument("--out", required=True, help="output folder (validate.json, validate.md, validate.png)")
    args = ap.parse_args()
    out, runs = Path(args.out), Path(args.runs)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    summaries = {}
    for name, (critic, stem) in CRITICS.items():
        folder = runs / f"diagnose-{args.agents}-{stem}"
        if not (folder / "diagnose.json").exists():
            subprocess.run(DIAGNOSE + ["--critic", critic, "--outcomes", args.outcomes, "--out", str(folder)],
                           check=True, stdout=subprocess.DEVNULL)
        summaries[name] = json.loads((folder / "diagnose.json").read_text())["summary"]
        rows.append({"picker": name, "CLS": cls(SIM / f"{stem}-{args.agents}-s0"),
                     **{f"{t} | {k}": v for t, target in TARGETS.items()
                        for k, v in figures(summaries[name], target).items()}})
    any_summary = next(iter(summaries.values()))
    rows.append({"picker": "PDM selection", "CLS": cls(SIM / OTHER_RUNS["PDM selection"].get(args.agents, "-")),
                 **{f"{t} | {k}": v for t, target in TARGETS.items()
                    for k, v in figures(any_summary, target, who="pdm").items()}})
    rows.append({"picker": "random-of-32", "CLS": cls(SIM / OTHER_RUNS["random-of-32"][args.agents]),
                 **{f"{t} | {k}": 0.0 for t in TARGETS for k in ("spearman_full", "spearman_deployed",
                                                                  "gap_closed")}})
    table = pd.DataFrame(rows)
    known = table[np.isfinite(table["CLS"])]
    agreement = {c: spearman(known[c].to_numpy(), known["CLS"].to_numpy()) for c in table.columns[2:]}
    (out / "validate.json").write_text(json.dumps({"agents": args.agents, "outcomes": args.outcomes,
                                                   "rows": rows, "spearman_with_cls": agreement,
                                                   "pickers_with_cls": int(len(known))}, indent=1))
    lines = [f"## Which within-state diagnostic predicts how a critic drives ({args.agents} agents)", "",
             f"CLS: the standard set, 423 scenarios, seed 0 ({'NR' if args.agents == 'log' else 'R'}). Each "
             f"diagnostic on the 48 held-out val scenes: median within-state Spearman over the full / the deployed "
             f"set, and the share of the oracle-over-random gap the pick closes among the deployed 32.", "",
             "| picker | CLS | " + " | ".join(c.replace(" | ", ": ") for c in table.columns[2:]) + " |",
             "|---|---|" + "---|" * (len(table.columns) - 2)]
    for r in rows:
        lines.append(f"| {r['picker']} | {r['CLS']:.4f} | " + " | ".join(f"{r[c]:.3f}" for c in table.columns[2:]) +
                     " |")
    lines.append(f"| **Spearman with CLS** ({len(known)} pickers) | | " +
                 " | ".join(f"**{agreement[c]:+.2f}**" for c in table.columns[2:]) + " |")
    (out / "validate.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(TARGETS), figsize=(4.2 * len(TARGETS), 3.6), sharey=True)
    for ax, t in zip(axes, TARGETS):
        c = f"{t} | gap_closed"
        ax.scatter(known[c], known["CLS"])
        for _, r in known.iterrows():
            ax.annotate(r["picker"].split(" (")[0], (r[c], r["CLS"]), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
        ax.set_xlabel(f"gap closed, {t}")
        ax.set_title(f"Spearman with CLS {agreement[c]:+.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"CLS ({'NR' if args.agents == 'log' else 'R'}, standard set)")
    fig.tight_layout()
    fig.savefig(out / "validate.png", dpi=130)


if __name__ == "__main__":
    main()
