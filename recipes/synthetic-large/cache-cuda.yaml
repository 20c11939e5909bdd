# rapid cache-features settings for the official-size teacher (teacher-cuda.yaml): the default model's scene slots
# (32 neighbours, 70 lanes, 25 route lanes), half precision on disk. The val cache adds --stride 10.
model_config: default
storage_dtype: float16
