# rapid train-teacher settings of the CPU teacher on the large synthetic world (train cache: cache.yaml; val cache:
# --stride 10). 1,200 optimiser steps at batch 64 (a seeded random quarter of the cached steps), the LR schedule
# ending with them: sized to train inside one 3-hour session of a 2-core machine beside the rest of the work, since
# runs/ does not survive between sessions (two longer runs, 3 epochs of every step, were lost that way;
# results/world/README.md). It resumes within a session: last.pt every 250 steps and on SIGTERM; rerun the same
# line. The model size was picked by val loss per hour of training.
model: small
epochs: 1
schedule_steps: 1200
batch_size: 64
warmup_epochs: 0.05
ema_warmup: true
val_every_steps: 300
val_samples: 256
save_every_steps: 250
seed: 3407
