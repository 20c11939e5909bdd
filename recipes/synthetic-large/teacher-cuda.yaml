# rapid train-teacher settings for one GPU: the official DiffusionPlanner size (6.0 M parameters, dropout 0.1)
# on the large synthetic world. Features from cache-cuda.yaml. Not yet run: no GPU was lent to this project's
# sessions so far (see results/world/README.md).
model: default
epochs: 30
batch_size: 256
learning_rate: 0.0005
warmup_epochs: 1.0
ema_decay: 0.999
val_every_steps: 1000
val_samples: 1024
val_batch_size: 256
save_every_steps: 1000
device: cuda
seed: 3407
