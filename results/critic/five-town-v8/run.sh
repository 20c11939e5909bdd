#!/usr/bin/env bash
# Stop 36 (issue 18): the critic diagnose against hindsight and against each plan's closed-loop outcome, and which
# diagnostic predicts how the critics of stops 32-35 drive. Run from the repository root with data/large-val, the
# critics under runs/ (results/critic/five-town-v4 ... v7) and their closed-loop runs in results/standard/sim:
#   bash results/critic/five-town-v8/run.sh [RUNS_DIR]
# Each --closed-loop diagnose simulates 48 scenes x 50 plans (2,400 runs of 8 s): 31 min NR, 66 min R on 2 CPU
# cores, each beside other jobs.
set -euo pipefail
runs=${1:-runs/critic-v8}
for agents in log idm; do
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --data-root data/large-val \
    --maps-root data/large-val/maps --split val --per-type 4 --max-scenarios 48 --closed-loop "$agents" \
    --commit-steps 40 --closed-loop-duration 8 --out "$runs/diagnose-shipped-cl-$agents" --no-progress
  python results/critic/five-town-v8/validate.py --outcomes "$runs/diagnose-shipped-cl-$agents/outcomes-$agents.json" \
    --agents "$agents" --runs "$runs" --out "results/critic/five-town-v8/validate-$agents"
done
