# rapid train-teacher settings that continue the CPU teacher of the large synthetic world across sessions: start from
# the shipped weights (--init-checkpoint checkpoints/synthetic-large/teacher.pt; the normalisers come with them) and
# run a fresh, shorter warm-up + cosine schedule on another seeded part of the cache. Each session's result is
# committed as the new checkpoint, so the next session continues from it even though runs/ is gone. It resumes
# within a session (last.pt every 250 steps and on SIGTERM; rerun the same line).
model: small
epochs: 1
schedule_steps: 2400
batch_size: 64
learning_rate: 0.0003
warmup_epochs: 0.02
ema_warmup: true
val_every_steps: 400
val_samples: 256
save_every_steps: 250
seed: 3408
