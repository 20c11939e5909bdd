# rapid build-buffer settings of the replay buffer behind checkpoints/synthetic-small/critic.pt (seed: make's SEED)
split: train
max_scenarios: 64
step_stride: 5
sim_agents: log
