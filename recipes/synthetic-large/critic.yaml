# rapid train-critic settings of checkpoints/synthetic-large/critic.pt (issue 18; seed: make's SEED): the many-actions
# recipe of recipes/synthetic-small/critic.yaml (gamma 0, width 128, 4,000 steps) with the plan-interaction features
# (clearances to the forecast agents and static objects, lane / route / red-light margins; a buffer of format 4) and
# the within-state loss at weight 4, chosen by `rapid diagnose critic` on held-out val states (results/critic/README.md).
# The shipped critic was trained on the 128-scenario buffer `make bundle-large` builds (`--max-scenarios 128`).
steps: 4000
hidden_dim: 128
gamma: 0.0
interactions: true
within_state_weight: 4.0
