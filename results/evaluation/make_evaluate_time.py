"""The wall time of `make evaluate`, summed from its runs: `timing.json` where `rapid simulate` recorded one, else the
wall time a closing note measured when the run was made (one worker each, another job on the other core).

    python results/evaluation/make_evaluate_time.py > table.md
"""
import json, os
sim = "results/standard/sim"
# runs of `make evaluate` without timing.json: their wall times as measured when they ran (one worker each, another
# job on the other core), from earlier closing notes
noted = {"log_replay-log": 9 * 60, "idm-log": 30 * 60, "teacher-log-s0": 35 * 60, "rapid-log-s0": 28 * 60,
         "rapid-random-log": 1282, "rapid-k1-log": 1056, "log_replay-idm": 776, "idm-idm": 2018,
         "teacher-idm-s0": 1805}
TEACHER_SUBSET = (326 + 461) / 2  # the six teacher subset runs took 326-461 s each (an earlier closing note); their mean is used
runs = ["log_replay-log", "idm-log", "teacher-log-s0", "rapid-log-s0", "rapid-random-log", "rapid-k1-log",
        "log_replay-idm", "idm-idm", "teacher-idm-s0", "rapid-idm-s0", "rapid-random-idm", "rapid-k1-idm"]
runs += [f"subset-{p}-{a}-s{s}" for s in (0, 1, 2) for a in ("log", "idm") for p in ("teacher", "rapid")]
rows, total, missing = [], 0.0, []
for r in runs:
    t = os.path.join(sim, r, "timing.json")
    if os.path.exists(t):
        w, src = sum(x["wall_s"] for x in json.load(open(t))), "timing.json"
    elif r in noted:
        w, src = noted[r], "closing note"
    elif r.startswith("subset-teacher"):
        w, src = TEACHER_SUBSET, "closing note: 326-461 s, mean"
    else:
        missing.append(r); continue
    rows.append((r, w, src)); total += w
print("| run | wall (min) | from |")
print("|---|---|---|")
for r, w, src in rows: print(f"| `{r}` | {w/60:.1f} | {src} |")
print(f"| **all {len(rows)} runs** | **{total/60:.0f}** ({total/3600:.2f} h) | |")
if missing:
    print("not run:", ", ".join(missing))
