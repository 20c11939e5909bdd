# rapid train-critic settings of the many-actions critic (issue 18; seed: make's SEED). gamma 0 was chosen by
# `rapid diagnose critic` over 0 / 0.9 on held-out val states (results/critic/README.md): with 33 scored actions per
# state Q is regressed on the reward itself, which ranks the candidates of a state better than a discounted value.
# The critic.pt shipped in checkpoints/synthetic-small predates this recipe (one action per state, gamma 0.9).
steps: 4000
hidden_dim: 128
gamma: 0.0
