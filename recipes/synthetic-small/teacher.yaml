# rapid train-teacher settings of checkpoints/synthetic-small/teacher.pt
model: small
epochs: 6
batch_size: 32
ema_warmup: true
val_every_steps: 500
seed: 3407
