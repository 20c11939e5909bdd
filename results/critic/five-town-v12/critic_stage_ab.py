"""The critic stage of RAPiD's step with the plan interactions of an earlier commit and of this one, interleaved in one
process (stop 40, issue 18).

    python results/critic/five-town-v12/critic_stage_ab.py --before 64c8d89 --out results/critic/five-town-v12/critic_stage_ab.json

`features.plan_interactions` of the `--before` revision is read with `git show` and loaded as a module of its own; the
two versions then take turns in the critic of one policy (the shipped bundle, batch 1, K = 32, NFE = 2, one thread,
the benchmark's busy synthetic inputs), so background load on a shared machine hits both alike. Reported: the medians
(and quartiles) of the critic and encoder stages and the median of the per-pair ratio before / after; then the plan
interactions alone (hot, interleaved likewise) at batch 1 × K = 32 and at a diagnose-sized batch of 16 scenes × 52 plans,
with the shipped critic's slots and features, and the largest difference between the two versions' features.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import rapid_planner.models.critic as critic_module
from rapid_planner.allocator import tune_malloc
from rapid_planner.benchmarks.rapid import build, synthetic_inputs
from rapid_planner.deploy import RAPiDPolicy
from rapid_planner.policy.deploy_config import DeployConfig


def module_at(revision: str, path: str, name: str):
    """The module `path` as it was at `revision` (git show), imported under `name`."""
    source = subprocess.run(["git", "show", f"{revision}:{path}"], check=True, capture_output=True, text=True).stdout
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(source)
    spec = importlib.util.spec_from_file_location(name, f.name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="git revision of the plan interactions to compare against")
    p.add_argument("--checkpoint", default="checkpoints/synthetic-large")
    p.add_argument("--steps", type=int, default=200, help="timed steps per version (after 10 warm-up pairs)")
    p.add_argument("--out", default=None, help="write the numbers to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(1)
    allocator = tune_malloc()
    before = module_at(args.before, "rapid_planner/features/plan_interactions.py", "plan_interactions_before")
    versions = {"before": before.plan_interactions, "after": critic_module.plan_interactions}
    ck = args.checkpoint
    teacher, student, critic = build("default", "cpu", f"{ck}/teacher.pt", f"{ck}/student.pt", f"{ck}/critic.pt")
    raw = synthetic_inputs(teacher.config)
    policy = RAPiDPolicy(teacher, student, critic, DeployConfig(num_candidates=32, nfe=2))
    rows = {name: {"critic": [], "encoder": []} for name in versions}
    try:
        for i in range(10 + args.steps):
            for name, fn in versions.items():
                critic_module.plan_interactions = fn
                timings = policy.plan(raw).timings
                if i >= 10:
                    rows[name]["critic"].append(timings["critic"])
                    rows[name]["encoder"].append(timings["encoder"])
    finally:
        critic_module.plan_interactions = versions["after"]
    result = {"before_revision": args.before, "checkpoint": ck, "steps": args.steps, "threads": 1, "allocator": allocator,
              "K": 32, "nfe": 2}
    for name, r in rows.items():
        q = statistics.quantiles(r["critic"], n=4)
        result[name] = {"critic_ms": statistics.median(r["critic"]), "critic_p25_ms": q[0], "critic_p75_ms": q[2],
                        "encoder_ms": statistics.median(r["encoder"])}
    result["ratio_before_after"] = statistics.median(
        [a / b for a, b in zip(rows["before"]["critic"], rows["after"]["critic"])])
    c = critic.config
    context = critic.state_input(policy.teacher.encode(policy.normalize(raw)), None, raw)[:, c.state_dim:]
    g = torch.Generator().manual_seed(0)
    for batch, k in ((1, 32), (16, 52)):
        t = 0.1 * torch.arange(1, c.future_len + 1)
        speed = 15.0 * torch.rand(batch, k, 1, generator=g)
        plans = torch.stack([speed * t, 0.3 * torch.randn(batch, k, 1, generator=g) * t,
                             0.05 * torch.randn(batch, k, 1, generator=g) * t], -1)
        ctx = context.expand(batch, -1)
        call = {name: (lambda fn=fn: fn(ctx, plans, *c.context_slots[:2], c.context_slots[3],
                                        features=c.interaction_features)) for name, fn in versions.items()}
        times = {name: [] for name in call}
        with torch.inference_mode():
            for i in range(10 + args.steps):
                for name, fn in call.items():
                    t0 = time.perf_counter()
                    fn()
                    if i >= 10:
                        times[name].append((time.perf_counter() - t0) * 1e3)
            diff = float((call["before"]() - call["after"]()).abs().max())
        result[f"interactions_B{batch}_K{k}"] = {
            **{f"{name}_ms": statistics.median(v) for name, v in times.items()},
            "ratio_before_after": statistics.median([a / b for a, b in zip(times["before"], times["after"])]),
            "max_abs_difference": diff}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
