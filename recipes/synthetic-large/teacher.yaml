# rapid train-teacher settings of the CPU teacher on the large synthetic world (train cache: cache.yaml, every
# step; val cache: --stride 10). Long: run it in the background and rerun the same line after any interruption
# (last.pt every 250 steps and on SIGTERM). The model size was picked by val loss per hour of training
# (results/world/README.md).
model: small
epochs: 3
batch_size: 64
warmup_epochs: 0.1
ema_warmup: true
val_every_steps: 500
val_samples: 256
save_every_steps: 250
seed: 3407
