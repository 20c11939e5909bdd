"""`rapid build-buffer` (Stage 1, paper III-E and Alg. 1 "Offline Replay Buffer Creation"): PDM-scored transitions.

For each planning step k of a scenario we store (s_k, s_{k+1}, a_k, r_k, done_k) with

- s = `critic_state(E(o))`, the pooled summary of the frozen teacher encoder (see `rapid_planner.models.critic`),
  s' the same 0.1 s later;
- a = the 8 s ego plan: from the log ("log": the expert's future poses; s' = the log's scene one step later) or from a
  closed-loop teacher rollout ("teacher": the plan the teacher output; s' = the next simulated step, after the
  controller executed it), via `rapid_planner.sim.runner.run_scenario(..., on_step=...)`;
- r = the modified PDM score of a on the scene of s (`rapid_planner.scoring.score`, one candidate), plus every
  sub-score;
- done = 1 at the scenario's last step (there is no s'; s' = s is stored and the TD target does not bootstrap).

Our choices where the paper is silent:
- Log steps whose expert future is shorter than 8 s (the log ends) are skipped; their scene still serves as s'.
- Balance: per scenario, both sources keep the same number of steps (evenly spaced over the longer one), so the
  buffer is 50/50 overall. With `step_stride` n only every n-th step is kept (s' is still 0.1 s later).
- Progress reference. The scorer normalises progress over the candidates it is given, so a single action would get
  progress 1 whenever it is valid. With `progress_reference="log"` (default) the action is scored together with the
  expert's 8 s future of the log at the same iteration and only its own row is kept: progress is then relative to
  max(own, expert's) weighted progress — a teacher plan that creeps along scores lower, the expert scores 1.
  `"none"` scores the action alone (the literal reading of r = S_PDM(o, a)). Raw progress (m) is always stored.
- The action is stored in the teacher's normalised ego-frame space the critic reads ([80, 4]: x, y, cos, sin after
  the state normaliser's ego slot) and in metres / radians in the ego frame ([80, 3]) for inspection.

Many actions per state (issue 18; `teacher_samples`, `student` + `student_samples`, `perturbations`). The paper's
buffer shows every state with one action, so nothing forces Q to depend on the action. With these options every kept
state also stores A alternative actions — M further teacher samples, the K candidates of one deployed student pass and
the structured perturbations of the executed action (`geometry.plan_perturbations`: lateral offsets, speed scalings, a
stop, a late brake) — scored in one call with the executed action against the same progress reference
(`pdm_scorer.score(progress_reference=...)`: each scores as in a pair with the expert's plan). The rollout still
executes the one action (log or teacher), so the states stay on the distribution the paper samples. The alternatives
have no next state of their own: the critic's TD target for them uses the executed action's s', 0.1 s later, when the
8 s plans of one state have barely begun to differ (`training.iql`).

Every transition also stores the ego's dynamics at s and s' (`features.ego_dynamics`: vx, vy, ax, ay, steering, yaw
rate; shard format 3), which the encoder summary lacks; a critic trained with `ego_dynamics` reads them. Format 4 adds
the scene context of s (`features.plan_interactions.plan_context` of the raw inputs, in the state dtype), from which a
critic with `interactions` computes how each stored action meets the scene. Format 5 adds the alternatives'
sub-scores, so that their totals can be aggregated again with progress normalised another way
(`scoring.pdm_scorer.aggregate`, `IQLConfig.progress_normalisation`).

On disk (`OUT/`): `buffer.json` (config, teacher, shard -> scenarios plan), `shards/shard_XXXXX.pt` (one group of
scenarios, both sources, written atomically; `torch.load(weights_only=True)`), `summary.json` (counts, reward
statistics, build rate, bytes per transition) and `rewards.png` (reward histogram per source). Re-running with the
same config skips finished shards; a different config in the same folder is refused. Shards are built in parallel
processes; every random draw (teacher noise, scenario subset) comes from the seed, so the result does not depend on
the number of workers.
"""
from __future__ import annotations

import dataclasses
import json
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from rapid_planner.atomic_io import atomic_torch_save, atomic_write_json
from rapid_planner.checkpoint import CheckpointError, safe_torch_load
from rapid_planner.figures import pyplot, save_figure
from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig
from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch
from rapid_planner.features.ego_dynamics import EGO_DYNAMICS_DIM, ego_dynamics
from rapid_planner.features.normalization import ego_plan_normalised
from rapid_planner.features.plan_interactions import context_dim, plan_context
from rapid_planner.geometry.angles import wrap_angle_atan2
from rapid_planner.geometry.frames import ego_to_global, global_to_ego
from rapid_planner.geometry.plan_perturbations import structured_perturbations
from rapid_planner.models.critic import critic_state, critic_state_dim
from rapid_planner.models.diffusion_planner.config import PRESETS
from rapid_planner.scoring.config import SCORERS, ScorerConfig
from rapid_planner.scoring.pdm_scorer import aggregate, score
from rapid_planner.sharded_job import pending, read_manifest, run_shards
from rapid_planner.sim.learned_planner import TeacherPlanner
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from rapid_planner.teacher import Teacher
from rapid_planner.timing import PLAN_DT_S
from rapid_planner.training.replay_buffer_config import ALT_KINDS, SOURCES, BufferConfig

SHARD_FORMAT = "rapid-replay-shard"
BUFFER_FORMAT = "rapid-replay-buffer"
FORMAT_VERSION = 5  # 2: the alternative actions (alt_*), version-1 shards read as having none; 3: the ego dynamics;
#                     4: the scene context of s; 5: the alternatives' sub-scores
SUBSCORES = ("multiplicative", "no_collision", "drivable_area", "driving_direction", "speed_limit", "centerline",
             "progress", "progress_raw", "ttc", "comfort", "lane_following", "proximity")
_TENSOR_KEYS = ("state", "next_state", "action", "action_m", "reward", "subscores", "done", "source", "scenario",
                "iteration")
_ALT_KEYS = ("alt_action", "alt_reward", "alt_kind")  # [N, A, 80, 4] float16, [N, A] float32, [N, A] int8
_EGO_KEYS = ("ego_dynamics", "next_ego_dynamics")  # [N, 6] float32 of s and s' (version 3; older shards lack them)
_CONTEXT_KEY = "context"  # [N, Dc] the scene context of s (version 4; older shards lack it)
_ALT_SUBSCORES_KEY = "alt_subscores"  # [N, A, len(SUBSCORES)] float32 the alternatives' sub-scores (version 5)


class ReplayBufferError(RuntimeError):
    """A replay buffer (or one of its shards) cannot be built or used; the message names the file and the problem."""




def scorer_config(name: str) -> ScorerConfig:
    """The scorer configuration a buffer's rewards were computed with (`BufferConfig.scorer`)."""
    if name not in SCORERS:
        raise ReplayBufferError(f"the buffer's scorer {name!r} is not one of {sorted(SCORERS)}")
    return SCORERS[name]()


def normalize_plan(plan_ego: np.ndarray, state_normalizer) -> np.ndarray:
    """Ego-frame plans [..., T, 3] (m, rad) -> the teacher's normalised [..., T, 4] (x, y, cos, sin; ego slot)."""
    plan = torch.as_tensor(np.asarray(plan_ego, dtype=np.float64))
    return ego_plan_normalised(plan, state_normalizer.mean[0, 0].double(),
                               state_normalizer.std[0, 0].double()).numpy().astype(np.float32)


# ---------------------------------------------------------------------------------------------------- the worker
def _load_teacher(spec: str, device: str, seed: int):
    if spec.startswith("untrained:"):
        name = spec.split(":", 1)[1]
        if name not in PRESETS:
            raise ReplayBufferError(f"teacher '{spec}': unknown preset (choose from {sorted(PRESETS)})")
        return Teacher.untrained(PRESETS[name](), device=device, seed=seed)
    return Teacher.from_checkpoint(spec, device=device)


class _ShardBuilder:
    """Everything one process needs to build shards: the dataset, the frozen teacher, the scorer config."""

    def __init__(self, config: BufferConfig):
        self.config = config
        self.teacher = _load_teacher(config.teacher, config.device, config.seed)
        self.future_len = int(self.teacher.config.future_len)  # poses per plan, at timing.PLAN_DT_S
        self.dataset = NuPlanDataset(config.data_root, config.maps_root, split=config.split,
                                     config=SceneBuilderConfig(future_horizon_s=self.future_len * PLAN_DT_S,
                                                               future_samples=self.future_len))
        self.feature_config = FeatureConfig.from_model_config(self.teacher.config)
        self.scorer_config = scorer_config(config.scorer)
        self.state_dtype = getattr(torch, config.state_dtype)
        self.student = None  # the deployed student's sampler, for the student alternatives
        if config.student_samples:
            from rapid_planner.deploy import RAPiDPolicy

            self.student = RAPiDPolicy.from_checkpoints(teacher=self.teacher, student=config.student,
                                                        device=config.device, num_candidates=config.student_samples,
                                                        selection="random", measure_time=False)

    # ---------------------------------------------------------------- pieces
    @torch.no_grad()
    def encode_states(self, scenes: Sequence) -> Tuple[Tensor, Tensor]:
        """critic_state [n, Ds] and scene context [n, Dc] of each scene (float32, CPU), in batches."""
        out, contexts = [], []
        for i in range(0, len(scenes), self.config.encode_batch):
            raw = to_torch(build_features_batch(scenes[i:i + self.config.encode_batch], self.feature_config),
                           self.teacher.device)
            out.append(critic_state(self.teacher.encode(self.teacher.normalize(raw))).float().cpu())
            contexts.append(plan_context(raw).float().cpu())
        return (torch.cat(out), torch.cat(contexts)) if out else (torch.zeros(0), torch.zeros(0))

    def reward(self, scene, plan_global: np.ndarray, reference: Optional[np.ndarray] = None
               ) -> Tuple[float, List[float]]:
        """The modified PDM score of one plan [80, 3] (global) and its sub-scores (`SUBSCORES` order).

        With a `reference` plan [80, 3] both are scored as one candidate set (progress normalised over the two) and
        the plan's row is returned.
        """
        totals, subs = self.rewards(scene, plan_global[None], reference)
        return float(totals[0]), subs[0].tolist()

    def rewards(self, scene, plans_global: np.ndarray, reference: Optional[np.ndarray] = None
                ) -> Tuple[np.ndarray, np.ndarray]:
        """`reward` of n plans [n, 80, 3] at once -> totals [n], sub-scores [n, len(SUBSCORES)].

        With a `reference`, one scorer call: each plan scores as in the pair (plan, reference); without one each plan
        is scored alone."""
        if reference is None:
            parts = [self.rewards_together(scene, p[None]) for p in plans_global]
            return np.concatenate([t for t, _ in parts]), np.concatenate([u for _, u in parts])
        stacked = np.concatenate([plans_global, reference[None]])
        totals, subs = self.rewards_together(scene, stacked, progress_reference=len(plans_global))
        return totals[:-1], subs[:-1]

    def rewards_together(self, scene, plans_global: np.ndarray, progress_reference: Optional[int] = None
                         ) -> Tuple[np.ndarray, np.ndarray]:
        result = score(scene, torch.as_tensor(plans_global, dtype=torch.float64), self.scorer_config,
                       progress_reference=progress_reference)
        subs = np.stack([getattr(result, k).detach().to("cpu", torch.float64).numpy() for k in SUBSCORES], -1)
        return result.total.detach().to("cpu", torch.float64).numpy(), subs

    @torch.no_grad()
    def alternatives(self, scene, plan_ego: np.ndarray, generator: torch.Generator) -> np.ndarray:
        """The A alternative actions of one state, ego frame [A, 80, 3] (`BufferConfig.alternative_kinds` order)."""
        c = self.config
        out: List[np.ndarray] = []
        if c.teacher_samples or c.student_samples:
            raw = to_torch(build_features_batch([scene], self.feature_config), self.teacher.device)
        if c.teacher_samples:
            m = c.teacher_samples
            batch = {k: v.expand(m, *v.shape[1:]).contiguous() for k, v in raw.items()}
            plans = self.teacher.plan(batch, noise=self.teacher.noise(m, generator))
            out.append(plans.detach().to("cpu", torch.float64).numpy())
        if c.student_samples:
            cand = self.student.plan(raw, generator=generator).candidates[0]
            out.append(self.student.to_ego_plan(cand).detach().to("cpu", torch.float64).numpy())
        if c.perturbations:
            out.append(structured_perturbations(plan_ego)[0])
        if not out:
            return np.zeros((0, self.future_len, 3))
        return np.concatenate(out)[:, :self.future_len]

    def _transitions(self, scenes: Sequence, plans_global: Sequence[Optional[np.ndarray]], steps: Sequence[int],
                     states: Tensor, contexts: Tensor, source: int, scenario: int,
                     references: Optional[Mapping[int, Optional[np.ndarray]]] = None,
                     generator: Optional[torch.Generator] = None) -> Dict[str, list]:
        """Transitions at `steps` of one trajectory of scenes (s' = the next scene; done at the last one).

        `references` maps a scene's iteration to the expert plan its progress is normalised against (see module doc).
        """
        rows: Dict[str, list] = {k: [] for k in (*_TENSOR_KEYS, *_ALT_KEYS, *_EGO_KEYS, _CONTEXT_KEY,
                                                 _ALT_SUBSCORES_KEY)}
        kinds = torch.tensor([ALT_KINDS.index(k) for k in self.config.alternative_kinds()], dtype=torch.int8)
        n = len(scenes)
        for k in steps:
            scene = scenes[k]
            origin = np.asarray(scene.ego.rear_axle[-1], dtype=np.float64)
            plan = plans_global[k]
            plan_ego = global_to_ego(plan, origin, wrap_angle_atan2)
            ref = None if references is None else references.get(int(scene.iteration))
            alt_ego = self.alternatives(scene, plan_ego, generator)
            alt_global = ego_to_global(alt_ego, origin, wrap_angle_atan2)
            totals, subscores = self.rewards(scene, np.concatenate([plan[None], alt_global]), ref)
            r, subs = float(totals[0]), subscores[0].tolist()
            rows["alt_action"].append(torch.from_numpy(normalize_plan(alt_ego, self.teacher.state_normalizer)))
            rows["alt_reward"].append(torch.from_numpy(totals[1:].astype(np.float32)))
            rows["alt_kind"].append(kinds)
            rows[_ALT_SUBSCORES_KEY].append(torch.from_numpy(subscores[1:].astype(np.float32)))
            last = k + 1 >= n
            rows["state"].append(states[k])
            rows[_CONTEXT_KEY].append(contexts[k])
            rows["next_state"].append(states[k] if last else states[k + 1])
            rows["ego_dynamics"].append(torch.from_numpy(ego_dynamics(scene)))
            rows["next_ego_dynamics"].append(torch.from_numpy(ego_dynamics(scene if last else scenes[k + 1])))
            rows["action"].append(torch.from_numpy(normalize_plan(plan_ego, self.teacher.state_normalizer)))
            rows["action_m"].append(torch.from_numpy(plan_ego.astype(np.float32)))
            rows["reward"].append(r)
            rows["subscores"].append(subs)
            rows["done"].append(last)
            rows["source"].append(source)
            rows["scenario"].append(scenario)
            rows["iteration"].append(int(scene.iteration))
        return rows

    # ---------------------------------------------------------------- sources
    def log_steps(self, scenario) -> Tuple[List, List[Optional[np.ndarray]], List[int]]:
        """Scenes of the log, the expert's 8 s future per step (None when the log ends sooner), usable steps."""
        builder = self.dataset.builder(scenario)
        scenes = [builder.build(i) for i in range(builder.num_iterations)]
        plans: List[Optional[np.ndarray]] = []
        for scene in scenes:
            fut = scene.ego_future
            ok = fut is not None and len(fut.rear_axle) >= self.future_len and np.isfinite(fut.rear_axle).all()
            plans.append(np.asarray(fut.rear_axle[:self.future_len], dtype=np.float64) if ok else None)
        usable = [k for k, p in enumerate(plans) if p is not None]
        return scenes, plans, usable

    def teacher_steps(self, scenario, generator: torch.Generator) -> Tuple[List, List[np.ndarray], List[int]]:
        """Scenes and plans of one closed-loop teacher rollout."""
        records: list = []
        planner = TeacherPlanner(teacher=self.teacher, generator=generator)  # one stream across the shard's rollouts
        kwargs: Dict[str, Any] = {"agents": self.config.sim_agents}
        if self.config.sim_duration_s is not None:
            kwargs["duration_s"] = self.config.sim_duration_s
        run_scenario(self.dataset, scenario, planner, SimulationConfig(**kwargs), on_step=records.append)
        scenes = [r.scene for r in records]
        plans = [np.asarray(r.plan, dtype=np.float64) for r in records]
        return scenes, plans, list(range(len(records)))

    # ---------------------------------------------------------------- one shard
    def build_shard(self, index: int, scenario_tokens: Sequence[str], path: Path) -> Dict[str, Any]:
        """Build and write one shard; returns its counts and timing."""
        t0 = time.perf_counter()
        c = self.config
        generator = torch.Generator().manual_seed(c.seed * 1_000_003 + index)
        parts: List[Dict[str, list]] = []
        for j, token in enumerate(scenario_tokens):
            scenario = self.dataset.scenario(token)
            runs = {}
            log_run = self.log_steps(scenario) if ("log" in c.sources or c.progress_reference == "log") else None
            if "log" in c.sources:
                runs["log"] = log_run
            if "teacher" in c.sources:
                runs["teacher"] = self.teacher_steps(scenario, generator)
            kept = {name: run[2][::c.step_stride] for name, run in runs.items()}
            if c.balance and len(kept) > 1:
                n = min(len(v) for v in kept.values())
                kept = {name: [v[i] for i in np.round(np.linspace(0, len(v) - 1, n)).astype(int)] if n else []
                        for name, v in kept.items()}
            for name, (scenes, plans, _) in runs.items():
                steps = kept[name]
                if not steps:
                    continue
                need = sorted(set(steps) | {k + 1 for k in steps if k + 1 < len(scenes)})
                enc, ctx = self.encode_states([scenes[k] for k in need])
                states = torch.zeros(len(scenes), enc.shape[1])
                states[need] = enc
                contexts = torch.zeros(len(scenes), ctx.shape[1])
                contexts[need] = ctx
                refs = None  # progress against the expert's plan of that iteration (a log action: its own)
                if log_run is not None and c.progress_reference == "log":
                    refs = {int(sc.iteration): p for sc, p in zip(log_run[0], log_run[1])}
                parts.append(self._transitions(scenes, plans, steps, states, contexts, SOURCES.index(name), j,
                                               refs, generator))
        fc = self.feature_config
        shard = _stack_rows(parts, self.state_dtype, self.teacher.config.hidden_dim, self.future_len,
                            c.alternatives, context_dim(fc.agent_num, fc.static_objects_num, fc.lane_num, fc.lane_len))
        shard.update({"format": SHARD_FORMAT, "format_version": FORMAT_VERSION, "shard": index,
                      "scenario_tokens": list(scenario_tokens)})
        check_shard(shard, str(path))
        atomic_torch_save(shard, path)
        counts = {name: int((shard["source"] == i).sum()) for i, name in enumerate(SOURCES)}
        return {"shard": index, "counts": counts, "seconds": time.perf_counter() - t0}


def _stack_rows(parts: List[Dict[str, list]], state_dtype: torch.dtype, hidden_dim: int,
                future_len: int, alternatives: int = 0, context_width: int = 0) -> Dict[str, Any]:
    ds = critic_state_dim(hidden_dim)
    rows: Dict[str, list] = {k: sum((p[k] for p in parts), [])
                             for k in (*_TENSOR_KEYS, *_ALT_KEYS, *_EGO_KEYS, _CONTEXT_KEY, _ALT_SUBSCORES_KEY)}
    n = len(rows["reward"])

    def stack(key, empty_shape, dtype):
        return torch.stack(rows[key]).to(dtype) if n else torch.zeros((0, *empty_shape), dtype=dtype)

    return {
        "state": stack("state", (ds,), state_dtype),
        "next_state": stack("next_state", (ds,), state_dtype),
        "action": stack("action", (future_len, 4), torch.float32),
        "action_m": stack("action_m", (future_len, 3), torch.float32),
        "reward": torch.tensor(rows["reward"], dtype=torch.float32),
        "subscores": torch.tensor(rows["subscores"], dtype=torch.float32).reshape(n, len(SUBSCORES)),
        "done": torch.tensor(rows["done"], dtype=torch.bool),
        "source": torch.tensor(rows["source"], dtype=torch.int8),
        "scenario": torch.tensor(rows["scenario"], dtype=torch.int32),
        "iteration": torch.tensor(rows["iteration"], dtype=torch.int32),
        "alt_action": stack("alt_action", (alternatives, future_len, 4), torch.float16),
        "alt_reward": stack("alt_reward", (alternatives,), torch.float32),
        "alt_kind": stack("alt_kind", (alternatives,), torch.int8),
        _ALT_SUBSCORES_KEY: stack(_ALT_SUBSCORES_KEY, (alternatives, len(SUBSCORES)), torch.float32),
        "ego_dynamics": stack("ego_dynamics", (EGO_DYNAMICS_DIM,), torch.float32),
        "next_ego_dynamics": stack("next_ego_dynamics", (EGO_DYNAMICS_DIM,), torch.float32),
        _CONTEXT_KEY: stack(_CONTEXT_KEY, (context_width,), state_dtype),
    }


def with_alternatives(shard: Dict[str, Any], future_len: int = 80) -> Dict[str, Any]:
    """A version-1 shard (one action per state) given empty alternatives (A = 0), in place."""
    n = shard["reward"].shape[0]
    if "alt_action" not in shard:
        future_len = int(shard["action"].shape[1]) if shard["action"].ndim == 3 else future_len
        shard.update(alt_action=torch.zeros(n, 0, future_len, 4, dtype=torch.float16),
                     alt_reward=torch.zeros(n, 0), alt_kind=torch.zeros(n, 0, dtype=torch.int8))
    return shard


def check_shard(shard: Mapping[str, Any], source: str) -> None:
    """Refuse a shard with missing keys, inconsistent lengths or non-finite rewards / latents / actions."""
    missing = [k for k in _TENSOR_KEYS if k not in shard]
    if missing:
        raise ReplayBufferError(f"{source}: replay shard lacks {missing}")
    n = shard["reward"].shape[0]
    bad_len = [k for k in _TENSOR_KEYS if not isinstance(shard[k], Tensor) or shard[k].shape[0] != n]
    if bad_len:
        raise ReplayBufferError(f"{source}: replay shard entries {bad_len} are not tensors of length {n}")
    with_alternatives(shard)  # type: ignore[arg-type]
    bad_alt = [k for k in _ALT_KEYS if not isinstance(shard[k], Tensor) or shard[k].shape[0] != n
               or shard[k].shape[1] != shard["alt_reward"].shape[1]]
    if bad_alt:
        raise ReplayBufferError(f"{source}: replay shard entries {bad_alt} are not [{n}, A, ...] tensors of one A")
    if int(shard.get("format_version", FORMAT_VERSION)) >= 3 or any(k in shard for k in _EGO_KEYS):
        bad_ego = [k for k in _EGO_KEYS if not isinstance(shard.get(k), Tensor)
                   or tuple(shard[k].shape) != (n, EGO_DYNAMICS_DIM)]
        if bad_ego:
            raise ReplayBufferError(f"{source}: replay shard entries {bad_ego} are missing or not [{n}, "
                                    f"{EGO_DYNAMICS_DIM}] tensors")
    if int(shard.get("format_version", FORMAT_VERSION)) >= 4 or _CONTEXT_KEY in shard:
        ctx = shard.get(_CONTEXT_KEY)
        if not isinstance(ctx, Tensor) or ctx.dim() != 2 or ctx.shape[0] != n:
            raise ReplayBufferError(f"{source}: replay shard entry '{_CONTEXT_KEY}' is missing or not an [{n}, Dc] "
                                    f"tensor")
    if int(shard.get("format_version", FORMAT_VERSION)) >= 5 or _ALT_SUBSCORES_KEY in shard:
        alt_sub = shard.get(_ALT_SUBSCORES_KEY)
        want = (n, int(shard["alt_reward"].shape[1]), len(SUBSCORES))
        if not isinstance(alt_sub, Tensor) or tuple(alt_sub.shape) != want:
            raise ReplayBufferError(f"{source}: replay shard entry '{_ALT_SUBSCORES_KEY}' is missing or not a "
                                    f"{list(want)} tensor")
    for key in ("reward", "state", "next_state", "action", "subscores", "alt_action", "alt_reward",
                *(k for k in (*_EGO_KEYS, _CONTEXT_KEY, _ALT_SUBSCORES_KEY) if k in shard)):
        x = shard[key]
        finite = torch.isfinite(x.float()).reshape(n, -1).all(-1) if n else torch.ones(0, dtype=torch.bool)
        if not bool(finite.all()):
            rows = torch.nonzero(~finite).flatten()[:5].tolist()
            raise ReplayBufferError(f"{source}: replay shard has non-finite (NaN / inf) '{key}' in "
                                    f"{int((~finite).sum())} of {n} transitions (rows {rows}...)")


# ---------------------------------------------------------------------------------------------------- processes
_WORKER: Optional[_ShardBuilder] = None


def _worker_init(config: BufferConfig) -> None:
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = _ShardBuilder(config)


def _worker_run(task: Tuple[int, List[str], str]) -> Dict[str, Any]:
    assert _WORKER is not None
    index, tokens, path = task
    return _WORKER.build_shard(index, tokens, Path(path))


def shard_path(out: Union[str, Path], index: int) -> Path:
    return Path(out) / "shards" / f"shard_{index:05d}.pt"


def plan_shards(config: BufferConfig) -> List[List[str]]:
    """Scenario tokens per shard: the filtered scenario list (seeded subset), in groups."""
    tokens = [s.token for s in NuPlanDataset(config.data_root, config.maps_root, split=config.split).scenarios]
    if config.scenario_tokens is not None:
        wanted = set(config.scenario_tokens)
        unknown = sorted(wanted - set(tokens))
        if unknown:
            raise ReplayBufferError(f"{config.data_root}: scenarios {unknown[:5]} are not in the split")
        tokens = [t for t in tokens if t in wanted]
    if config.max_scenarios is not None and config.max_scenarios < len(tokens):
        tokens = sorted(random.Random(config.seed).sample(tokens, config.max_scenarios))
    if not tokens:
        raise ReplayBufferError(f"{config.data_root}: no scenarios to build a buffer from")
    k = config.scenarios_per_shard
    return [tokens[i:i + k] for i in range(0, len(tokens), k)]


def build_buffer(config: BufferConfig, progress: bool = True) -> Dict[str, Any]:
    """Build (or finish) the buffer in `config.out`; returns the summary (also written to summary.json)."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    shards = plan_shards(config)
    manifest_path = out / "buffer.json"
    identity = config.identity()
    old = read_manifest(manifest_path, ReplayBufferError)
    if old is not None and (old.get("config") != identity or old.get("shards") != shards):
        raise ReplayBufferError(f"{manifest_path}: the folder holds a buffer built with another configuration; "
                                f"use a new --out folder (or delete this one)")
    t0 = time.perf_counter()
    builder = _ShardBuilder(config) if config.workers == 1 else None
    teacher_info = _teacher_info(config, builder)
    manifest = {"format": BUFFER_FORMAT, "format_version": FORMAT_VERSION, "config": identity, "shards": shards,
                "sources": list(SOURCES), "subscores": list(SUBSCORES), **teacher_info}
    atomic_write_json(manifest_path, manifest)
    todo = pending([(i, tokens, str(shard_path(out, i))) for i, tokens in enumerate(shards)], lambda t: t[2])
    run = _worker_run if builder is None else (lambda t: builder.build_shard(t[0], t[1], Path(t[2])))
    results = run_shards(run, todo, config.workers, initializer=_worker_init, initargs=(config,),
                         start_method="spawn", progress=progress, desc="build-buffer", total=len(shards),
                         initial=len(shards) - len(todo))
    elapsed = time.perf_counter() - t0
    summary = summarize_buffer(out, built_now=sum(sum(r["counts"].values()) for r in results), seconds=elapsed)
    return summary


def _teacher_info(config: BufferConfig, builder: Optional[_ShardBuilder]) -> Dict[str, Any]:
    teacher = builder.teacher if builder is not None else _load_teacher(config.teacher, "cpu", config.seed)
    sn = teacher.state_normalizer
    return {"teacher": {"source": teacher.source or config.teacher, "config": teacher.config.to_dict()},
            "state_dim": critic_state_dim(teacher.config.hidden_dim),
            "encoder_hidden_dim": teacher.config.hidden_dim,
            "state_normalizer_ego": {"mean": sn.mean[0, 0].tolist(), "std": sn.std[0, 0].tolist()}}


# ---------------------------------------------------------------------------------------------------- reading
@dataclass
class ReplayBuffer:
    """All transitions of a buffer in memory (states in their storage dtype)."""

    state: Tensor  # [N, Ds] s = critic_state(E(o))
    next_state: Tensor  # [N, Ds] s' (= s where done)
    action: Tensor  # [N, 80, 4] normalised ego plan
    reward: Tensor  # [N] modified PDM score
    done: Tensor  # [N] bool, last step of its scenario
    source: Tensor  # [N] int8 index into SOURCES
    scenario: Tensor  # [N] int64 global scenario index (into `scenario_tokens`)
    iteration: Tensor  # [N] int32 simulation iteration of s
    subscores: Tensor  # [N, len(SUBSCORES)]
    alt_action: Tensor  # [N, A, 80, 4] float16 the alternative actions of each state (A = 0: the paper's buffer)
    alt_reward: Tensor  # [N, A] their modified PDM scores (same progress reference as `reward`)
    alt_kind: Tensor  # [N, A] int8 index into ALT_KINDS
    ego_dynamics: Optional[Tensor] = None  # [N, 6] the ego's dynamics at s (`features.ego_dynamics`); None: a v1/v2 buffer
    next_ego_dynamics: Optional[Tensor] = None  # [N, 6] the same at s'
    context: Optional[Tensor] = None  # [N, Dc] the scene context of s (`plan_context`); None: a buffer before v4
    alt_subscores: Optional[Tensor] = None  # [N, A, len(SUBSCORES)] the alternatives' sub-scores; None: before v5
    scenario_tokens: List[str] = field(default_factory=list)  # token per global scenario index
    manifest: Dict[str, Any] = field(default_factory=dict)  # buffer.json

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def subset(self, mask: Tensor) -> "ReplayBuffer":
        names = [f.name for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), Tensor)]
        return ReplayBuffer(**{n: getattr(self, n)[mask] for n in names}, scenario_tokens=self.scenario_tokens,
                            manifest=self.manifest)

    def with_ego_dynamics(self, source: str = "buffer") -> "ReplayBuffer":
        """The same transitions with the ego's dynamics appended to s and s' (the state a critic with
        `CriticConfig.ego_dynamics` reads, `Critic.state_input`); a buffer built before they were stored is refused."""
        if self.ego_dynamics is None or self.next_ego_dynamics is None:
            raise ReplayBufferError(f"{source}: the buffer stores no ego dynamics (shard format < 3); rebuild it with "
                                    f"`rapid build-buffer` to train a critic that reads them")
        names = [f.name for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), Tensor)]
        fields = {n: getattr(self, n) for n in names}
        fields["state"] = torch.cat([self.state, self.ego_dynamics.to(self.state.dtype)], dim=-1)
        fields["next_state"] = torch.cat([self.next_state, self.next_ego_dynamics.to(self.state.dtype)], dim=-1)
        return ReplayBuffer(**fields, scenario_tokens=self.scenario_tokens, manifest=self.manifest)

    def with_progress_per_state(self, source: str = "buffer") -> "ReplayBuffer":
        """The same transitions with every state's rewards aggregated again with progress normalised over the
        state's own actions (the executed one and its alternatives, PDM's rule: `pdm_scorer.aggregate` with no
        reference), as `rapid diagnose critic` and PDM selection score a candidate set. The stored rewards normalise
        each action against the expert's plan alone, so every action that progresses further than the expert gets
        EP = 1, and a critic trained on them has no reason to prefer the longer of two safe plans. Needs the
        alternatives' sub-scores (shard format 5)."""
        if self.alt_subscores is None:
            raise ReplayBufferError(f"{source}: the buffer stores no sub-scores of its alternative actions (shard "
                                    f"format < 5); rebuild it with `rapid build-buffer` to normalise progress per "
                                    f"state")
        sub = torch.cat([self.subscores[:, None], self.alt_subscores], 1).double()  # [N, 1 + A, len(SUBSCORES)]
        col = {k: sub[..., i] for i, k in enumerate(SUBSCORES)}
        _, total = aggregate(col["multiplicative"], col["progress_raw"], col["ttc"], col["comfort"],
                             col["lane_following"], col["proximity"],
                             scorer_config(str(self.manifest.get("config", {}).get("scorer", "diffusion_es"))))
        total = total.float()
        names = [f.name for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), Tensor)]
        fields = {n: getattr(self, n) for n in names}
        fields.update(reward=total[:, 0].contiguous(), alt_reward=total[:, 1:].contiguous())
        return ReplayBuffer(**fields, scenario_tokens=self.scenario_tokens, manifest=self.manifest)

    def split_by_scenario(self, held_out_fraction: float, seed: int = 0) -> Tuple["ReplayBuffer", "ReplayBuffer"]:
        """(train, held-out): whole scenarios are held out (a seeded choice), so held-out states are unseen."""
        ids = sorted(set(self.scenario.tolist()))
        k = int(round(held_out_fraction * len(ids)))
        if held_out_fraction > 0 and len(ids) > 1:
            k = min(max(k, 1), len(ids) - 1)
        held = set(random.Random(seed).sample(ids, k)) if k else set()
        mask = torch.tensor([int(i) in held for i in self.scenario.tolist()], dtype=torch.bool)
        return self.subset(~mask), self.subset(mask)


def read_shard(path: Union[str, Path]) -> Dict[str, Any]:
    """One shard, validated (`check_shard`)."""
    try:
        shard = safe_torch_load(path)
    except CheckpointError as e:
        raise ReplayBufferError(str(e)) from None
    if not isinstance(shard, Mapping) or shard.get("format") != SHARD_FORMAT:
        raise ReplayBufferError(f"{path}: not a replay shard (no format tag '{SHARD_FORMAT}')")
    if int(shard.get("format_version", 0)) > FORMAT_VERSION:
        raise ReplayBufferError(f"{path}: shard format {shard.get('format_version')} is newer than this reader")
    check_shard(shard, str(path))
    return dict(shard)


def load_buffer(folder: Union[str, Path]) -> ReplayBuffer:
    """Every shard of a finished buffer, concatenated (a missing shard is an error naming it)."""
    folder = Path(folder)
    manifest_path = folder / "buffer.json"
    if not manifest_path.is_file():
        raise ReplayBufferError(f"{folder}: no buffer.json (not a replay buffer folder; run `rapid build-buffer`)")
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        raise ReplayBufferError(f"{manifest_path}: no shard plan")
    parts, tokens = [], []
    for i, shard_tokens in enumerate(shards):
        path = shard_path(folder, i)
        if not path.is_file():
            raise ReplayBufferError(f"{path}: shard missing (the build did not finish; re-run `rapid build-buffer` "
                                    f"with the same arguments to resume)")
        shard = read_shard(path)
        shard["scenario"] = shard["scenario"].long() + len(tokens)
        tokens += list(shard_tokens)
        parts.append(shard)
    if not parts:
        raise ReplayBufferError(f"{folder}: the buffer has no shards")
    widths = sorted({int(p["alt_reward"].shape[1]) for p in parts})
    if len(widths) > 1:
        raise ReplayBufferError(f"{folder}: shards hold different numbers of alternative actions {widths}")
    cat = {k: torch.cat([p[k] for p in parts]) for k in (*_TENSOR_KEYS, *_ALT_KEYS) if k != "action_m"}
    optional = {"the ego dynamics": _EGO_KEYS, "the scene context": (_CONTEXT_KEY,),
                "the alternatives' sub-scores": (_ALT_SUBSCORES_KEY,)}
    for what, keys in optional.items():  # stored by every shard or by none
        present = [all(k in p for k in keys) for p in parts]
        if all(present):
            cat.update({k: torch.cat([p[k] for p in parts]) for k in keys})
        elif any(present):
            raise ReplayBufferError(f"{folder}: some shards store {what} and some do not (built by different "
                                    f"versions); rebuild the buffer in a new folder")
    if cat["reward"].numel() == 0:
        raise ReplayBufferError(f"{folder}: the buffer holds no transitions")
    return ReplayBuffer(state=cat["state"], next_state=cat["next_state"], action=cat["action"], reward=cat["reward"],
                        done=cat["done"], source=cat["source"], scenario=cat["scenario"],
                        iteration=cat["iteration"], subscores=cat["subscores"], alt_action=cat["alt_action"],
                        alt_reward=cat["alt_reward"], alt_kind=cat["alt_kind"],
                        ego_dynamics=cat.get("ego_dynamics"), next_ego_dynamics=cat.get("next_ego_dynamics"),
                        context=cat.get(_CONTEXT_KEY), alt_subscores=cat.get(_ALT_SUBSCORES_KEY),
                        scenario_tokens=tokens,
                        manifest=manifest)


def summarize_buffer(folder: Union[str, Path], built_now: int = 0, seconds: float = 0.0) -> Dict[str, Any]:
    """Counts and reward statistics per source, storage per transition; writes summary.json and rewards.png."""
    folder = Path(folder)
    buf = load_buffer(folder)
    files = sorted((folder / "shards").glob("shard_*.pt"))
    total_bytes = sum(p.stat().st_size for p in files)
    per_source = {}
    for i, name in enumerate(SOURCES):
        r = buf.reward[buf.source == i]
        if len(r):
            per_source[name] = {"count": len(r), "reward_mean": float(r.mean()), "reward_min": float(r.min()),
                                "reward_median": float(r.median()), "fraction_zero": float((r == 0).float().mean()),
                                "subscore_means": {k: float(buf.subscores[buf.source == i, j].mean())
                                                   for j, k in enumerate(SUBSCORES)}}
    alternatives = {}
    for i, kind in enumerate(ALT_KINDS):
        r = buf.alt_reward[buf.alt_kind == i]
        if len(r):
            alternatives[kind] = {"count": len(r), "reward_mean": float(r.mean()), "reward_min": float(r.min()),
                                  "fraction_zero": float((r == 0).float().mean())}
    if buf.alt_reward.shape[1]:
        every = torch.cat([buf.reward[:, None], buf.alt_reward], 1)
        alternatives["within_state_reward_std"] = float(every.std(1).mean())
    summary = {"transitions": len(buf), "scenarios": len(buf.scenario_tokens), "per_source": per_source,
               "alternatives_per_state": int(buf.alt_reward.shape[1]), "alternatives": alternatives,
               "bytes_per_transition": total_bytes / max(len(buf), 1), "state_dim": int(buf.state.shape[1]),
               "state_dtype": str(buf.state.dtype).replace("torch.", ""), "built_now": built_now,
               "seconds": seconds, "transitions_per_s": built_now / seconds if seconds > 0 and built_now else None}
    atomic_write_json(folder / "summary.json", summary)
    plot_reward_histogram(buf, folder / "rewards.png")
    return summary


def plot_reward_histogram(buf: ReplayBuffer, path: Union[str, Path]) -> Path:
    """Histogram of the rewards of each source (one picture)."""
    fig, ax = pyplot().subplots(figsize=(6.4, 4.0))
    bins = np.linspace(0.0, 1.0, 41)
    for i, name in enumerate(SOURCES):
        r = buf.reward[buf.source == i].numpy()
        if len(r):
            ax.hist(r, bins=bins, alpha=0.6, label=f"{name} (n={len(r)}, mean {r.mean():.3f})")
    ax.set_xlabel("reward r = modified PDM score")
    ax.set_ylabel("transitions")
    ax.set_yscale("log")
    ax.set_title("Replay buffer rewards per source")
    ax.legend(loc="upper left")
    return save_figure(fig, path, dpi=100)


__all__ = ["BufferConfig", "ReplayBuffer", "ReplayBufferError", "build_buffer", "load_buffer", "read_shard",
           "check_shard", "summarize_buffer", "plot_reward_histogram", "normalize_plan", "SOURCES", "SUBSCORES"]
