"""Val loss against training wall time of the two teacher sizes trained side by side (results/world/README.md).

    python results/world/model_size/plot.py      # reads <size>-history.json here, writes val_loss_per_hour.png
"""
import json
from pathlib import Path

from rapid_planner.figures import pyplot, save_figure

here = Path(__file__).resolve().parent
fig, ax = pyplot().subplots(figsize=(6, 4))
for size in ("small", "medium"):
    evals = json.loads((here / f"{size}-history.json").read_text())["evals"]
    ax.plot([e["hours"] for e in evals], [e["val_loss"] for e in evals], "o-", label=size)
ax.set_xlabel("training wall time (h), 1 thread each, side by side")
ax.set_ylabel("val loss (EMA weights)")
ax.set_yscale("log")
ax.grid(alpha=0.3)
ax.legend()
save_figure(fig, here / "val_loss_per_hour.png", dpi=110)
