# rapid cache-features settings of the teacher trained on `rapid generate-data --size large` (train split, every
# step; the val cache adds --stride 10). Half precision on disk: 7.9 GB for the 220,000 train steps.
model_config: small
storage_dtype: float16
