# rapid train-critic settings of checkpoints/synthetic-small/critic.pt (seed: make's SEED)
steps: 4000
hidden_dim: 128
