# rapid build-buffer settings of the replay buffer behind checkpoints/synthetic-small/critic.pt (seed: make's SEED).
# Every kept state is stored with its executed action (log or teacher rollout, as in the paper) and 24 scored
# alternatives: 8 more teacher samples, 16 candidates of the bundle's student (one deployed pass) and the 9
# structured perturbations of the executed action (issue 18). The student comes from --checkpoint (or --student);
# `make reproduce` builds a first buffer before any student exists with --student-samples 0.
split: train
max_scenarios: 64
step_stride: 5
sim_agents: log
teacher_samples: 8
student_samples: 16
perturbations: true
