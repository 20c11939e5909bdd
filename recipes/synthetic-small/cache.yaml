# rapid cache-features settings of checkpoints/synthetic-small (train split; the val cache adds --stride 10)
model_config: small
