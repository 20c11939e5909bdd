# rapid cache-features settings of the CPU teacher on `rapid generate-data --size large` (train split; the val cache
# adds --stride 10). Half precision on disk (~10 GB for the train split). The stride thins each scenario's own
# iterations, but the large preset's scenarios overlap in time and the cache keeps one step per 0.1 s of a log
# (dedupe), so stride 3 still caches 291,625 of the 292,184 train steps; the teacher recipe samples from them.
model_config: small
storage_dtype: float16
stride: 3
