"""Every harness planner by name (`rapid simulate --planner`, the benchmarks, the devkit-agreement tests)."""
from __future__ import annotations

from typing import Dict, Optional

from rapid_planner.sim.idm_planner import IDMPlanner
from rapid_planner.sim.learned_planner import RAPiDPlanner, TeacherPlanner
from rapid_planner.sim.log_replay_planner import LogReplayPlanner
from rapid_planner.sim.planner import Planner

PLANNERS = ("log_replay", "idm", "teacher", "rapid")


def build_planner(kind: str, checkpoint: Optional[str] = None, checkpoints: Optional[Dict[str, str]] = None,
                  device: Optional[str] = None, options: Optional[Dict[str, object]] = None) -> Planner:
    """A fresh planner by name: log_replay | idm | teacher (needs `checkpoint`) | rapid (needs `checkpoints`).

    `options` go to the learned planners: `seed` (both) and the `DeployConfig` fields of RAPiD (num_candidates,
    nfe, selection, ...).
    """
    options = dict(options or {})
    if kind == "log_replay":
        return LogReplayPlanner()
    if kind == "idm":
        return IDMPlanner()
    if kind == "teacher":
        return TeacherPlanner(checkpoint=checkpoint, device=device, seed=int(options.get("seed", 0)))
    if kind == "rapid":
        checkpoints = dict(checkpoints or {})
        missing = [k for k in ("teacher", "student") if k not in checkpoints]
        if missing:
            raise ValueError(f"the rapid planner needs checkpoints {missing} (teacher=…, student=…, critic=…)")
        return RAPiDPlanner(device=device, **checkpoints, **options)
    raise ValueError(f"unknown planner {kind!r} (log_replay, idm, teacher, rapid)")
