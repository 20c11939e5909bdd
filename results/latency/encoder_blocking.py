"""Encoder per scene at batch 1 and 16, mixer rows unblocked (BLOCK_ROWS = 0) vs in cache blocks of 32, one thread,
alternating in one process (thread CPU time, ms per scene). Run from the repository root: python results/latency/encoder_blocking.py"""
import time, statistics, torch
from rapid_planner.allocator import tune_malloc; tune_malloc()
torch.set_num_threads(1)
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner
import rapid_planner.models.diffusion_planner.encoder as E
from rapid_planner.benchmarks.teacher import synthetic_inputs
cfg = PRESETS["default"]()
m = DiffusionPlanner(cfg).eval()
for batch in (1, 16):
    inp = synthetic_inputs(cfg, batch=batch)
    res = {0: [], 32: []}
    with torch.inference_mode():
        for i in range(8 if batch > 1 else 20):
            for s in (0, 32):
                E.BLOCK_ROWS = s
                t = time.thread_time(); m.encode(inp); res[s].append((time.thread_time() - t) * 1e3 / batch)
    print(f"batch {batch}: per scene ms, unblocked min {min(res[0]):.1f} med {statistics.median(res[0]):.1f} | blocked32 min {min(res[32]):.1f} med {statistics.median(res[32]):.1f}")
