# rapid cache-features settings of the CPU teacher on `rapid generate-data --size large` (train split; the val cache
# adds --stride 10). Half precision on disk. stride 3 keeps every third 0.1 s of each log (~97,000 train steps,
# ~3.3 GB): the CPU recipe's 1,200 steps x 64 samples draw from them. The shipped teacher
# (checkpoints/synthetic-large) was trained on the cache of before that stride ran over log time, when stride 3
# still kept 291,625 of the 292,184 steps (the large preset's scenarios overlap).
model_config: small
storage_dtype: float16
stride: 3
