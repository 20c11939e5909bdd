"""Stop 38: in how many standard-set scenarios each picker has an at-fault collision (NC < 1), per scenario type and
agent kind, from the runs' results.parquet. Run from the repository root:
    python results/critic/five-town-v10/collisions_by_type.py > results/critic/five-town-v10/collisions_by_type.json
"""
import json

import pandas as pd

SIM = "results/standard/sim/"
PICKERS = {"shipped critic": "rapid-large-inter128", "PDM selection at run time": "rapid-large-pdm-runtime",
           "sub-score heads, run-time buffer": "rapid-large-pdmheads-rt",
           "ranking critic, run-time buffer": "rapid-large-rank-rt"}

out = {}
for agents in ("log", "idm"):
    runs = {k: pd.read_parquet(f"{SIM}{v}-{agents}-s0/results.parquet").set_index("token") for k, v in PICKERS.items()}
    hit = pd.DataFrame({k: r["no_ego_at_fault_collisions"] < 1 for k, r in runs.items()})
    types = runs["shipped critic"]["scenario_type"]
    neither = ~hit["shipped critic"] & ~hit["PDM selection at run time"]
    out[agents] = {
        "scenarios": len(hit),
        "collisions": {k: int(v) for k, v in hit.sum().items()},
        "collides_where_neither_shipped_nor_pdm_does": {k: int((hit[k] & neither).sum()) for k in list(PICKERS)[2:]},
        "by_type": {t: {k: int(v) for k, v in row.items()}
                    for t, row in hit.join(types).groupby("scenario_type").sum().iterrows()},
    }
print(json.dumps(out, indent=1))
