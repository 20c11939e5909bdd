# rapid train-critic settings of the many-actions critic (issue 18; seed: make's SEED). gamma 0 was chosen by
# `rapid diagnose critic` over 0 / 0.9 on held-out val states (results/critic/README.md): with 33 scored actions per
# state Q is regressed on the reward itself, which ranks the candidates of a state better than a discounted value.
# checkpoints/synthetic-small/critic.pt was trained with it (seed 0).
steps: 4000
hidden_dim: 128
gamma: 0.0
