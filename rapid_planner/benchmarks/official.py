"""The official DiffusionPlanner planner's step, timed beside the teacher and RAPiD by `rapid bench latency`, where the
official code is importable (the user brings it: the official repository installed, e.g. `pip install -e`, with the
packages its model imports: timm, the torchvision built for this torch, mmengine). Nothing of it is copied here: this
module imports it, or says why it cannot.

Per planning step, after building its inputs, the official planner (`diffusion_planner/planner/planner.py`,
`DiffusionPlanner.compute_planner_trajectory`) runs

    inputs = config.observation_normalizer(inputs)     the official ObservationNormalizer of args.json
    _, outputs = planner(inputs)                       `Diffusion_Planner.forward`: encoder, then the decoder's
                                                       DPM-Solver++ sampling (11 DiT calls) and state de-normalisation
    outputs["prediction"][0, 0] -> float64 numpy, heading arctan2(sin, cos)     (`outputs_to_trajectory`)

in the grad mode it finds: the planner never disables autograd (its sampler runs under no_grad, its encoder does not),
and nuPlan's simulation leaves it on for a planner that does not use the devkit's ModelLoader. `official_step` times
exactly these calls, in that grad mode, with `Diffusion_Planner` built from an args.json of the teacher's configuration
and normalisers (`official_args_dict`, read by the official `Config`) and loaded strictly with the teacher's state dict.
Feature building is ours for every planner (the benchmark's `features` column; the official data processor's own cost
is measured separately); the devkit's conversion of the plan to EgoStates, which every planner does alike, is left out.
"""
from __future__ import annotations

import importlib
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping

import numpy as np
import torch

from rapid_planner.benchmarks.timing import device_sync
from rapid_planner.models.diffusion_planner.checkpoint_io import ARGS_FILE, official_args_dict

OFFICIAL_MODEL = "diffusion_planner.model.diffusion_planner"  # module of `Diffusion_Planner`
OFFICIAL_CONFIG = "diffusion_planner.utils.config"  # module of `Config` (reads args.json)
STAGES = ("normalize", "encoder", "sampler", "output", "total")


class OfficialUnavailable(RuntimeError):
    """The official DiffusionPlanner code cannot be imported here; the message says why."""


def import_official() -> Dict[str, Any]:
    """{"Diffusion_Planner": class, "Config": class} from the official code, or `OfficialUnavailable` with the reason
    (the import error as raised, e.g. a missing package the official model imports)."""
    try:
        model = importlib.import_module(OFFICIAL_MODEL)
        config = importlib.import_module(OFFICIAL_CONFIG)
        return {"Diffusion_Planner": model.Diffusion_Planner, "Config": config.Config}
    except Exception as e:  # noqa: BLE001 - an import of foreign code can fail in any way; report it
        reason = (str(e).strip().splitlines() or [""])[0][:300]
        raise OfficialUnavailable(f"the official DiffusionPlanner code is not importable ({OFFICIAL_MODEL}: "
                                  f"{type(e).__name__}: {reason})") from e


@dataclass
class OfficialPlanner:
    """The official model and observation normaliser, on the teacher's device, in eval mode."""

    model: torch.nn.Module  # official `Diffusion_Planner`
    observation_normalizer: Any  # official `ObservationNormalizer` (from the official `Config`)
    device: torch.device
    grad: bool = True  # the grad mode the planner runs in (True: as the official planner leaves it)
    marks: List[float] = field(default_factory=list)  # clock readings taken inside the forward (decoder start)


def official_planner(teacher: Any, grad: bool = True) -> OfficialPlanner:
    """The official `Diffusion_Planner` of the teacher's configuration, normalisers and weights (strict load)."""
    official = import_official()
    with tempfile.TemporaryDirectory() as folder:
        args_file = Path(folder) / ARGS_FILE
        args = official_args_dict(teacher.config, teacher.observation_normalizer, teacher.state_normalizer)
        args["device"] = teacher.device.type  # the training device key, which the official encoder reads
        args_file.write_text(json.dumps(args))
        config = official["Config"](str(args_file), guidance_fn=None)
    model = official["Diffusion_Planner"](config)
    model.load_state_dict(teacher.model.state_dict(), strict=True)
    model = model.eval().to(teacher.device)
    planner = OfficialPlanner(model, config.observation_normalizer, teacher.device, grad)
    sync = device_sync(teacher.device)

    def decoder_starts(module: torch.nn.Module, args: Any) -> None:
        sync()
        planner.marks.append(time.perf_counter())

    model.decoder.register_forward_pre_hook(decoder_starts)
    return planner


def official_step(planner: OfficialPlanner, raw: Mapping[str, torch.Tensor]) -> Dict[str, float]:
    """One official planning step on raw features of one scene (batch 1) -> ms of normalise / encoder / sampler /
    output and the total; the ego plan [80, 3] (x, y, heading, float64 numpy) is the planner's."""
    sync = device_sync(planner.device)
    planner.marks.clear()
    with torch.set_grad_enabled(planner.grad):
        sync()
        t0 = time.perf_counter()
        inputs = planner.observation_normalizer(raw)  # a copy: the raw features stay as they are
        sync()
        t1 = time.perf_counter()
        _, outputs = planner.model(inputs)
        sync()
        t3 = time.perf_counter()
        predictions = outputs["prediction"][0, 0].detach().cpu().numpy().astype(np.float64)
        heading = np.arctan2(predictions[:, 3], predictions[:, 2])[..., None]
        plan = np.concatenate([predictions[..., :2], heading], axis=-1)
        t4 = time.perf_counter()
    del plan
    t2 = planner.marks[-1]
    return {"normalize": (t1 - t0) * 1e3, "encoder": (t2 - t1) * 1e3, "sampler": (t3 - t2) * 1e3,
            "output": (t4 - t3) * 1e3, "total": (t4 - t0) * 1e3}
