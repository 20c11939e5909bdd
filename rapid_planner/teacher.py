"""The frozen DiffusionPlanner teacher as a small Python API (what a notebook, the planner and the trainers call).

    from rapid_planner.teacher import Teacher
    teacher = Teacher.from_checkpoint("checkpoints/diffusion_planner")   # args.json + model.pth, or our .pt file
    inputs = teacher.normalize(raw_features)        # dict of [B, ...] tensors (ego frame) -> model inputs
    encoded = teacher.encode(inputs)                # {"encoding": [B, N, D], masks, positions, ...}
    x0 = teacher.denoise(x_t, t, encoded, inputs)   # one DiT call: x_t [B, P, (F+1)*4] at t [B] -> x0 prediction
    out = teacher.sample(inputs)                    # official sampling: {"x0": [B,P,F+1,4], "prediction": [B,P,F,4]}
    plan = teacher.plan(raw_features)               # ego plan [B, F, 3]: x, y, heading (m, m, rad)

Everything is batched and device-agnostic; `sample` / `plan` run without gradients.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Union

import torch
from torch import Tensor

from rapid_planner.checkpoint import PathLike
from rapid_planner.diffusion.teacher_sampling import sample_teacher_x0
from rapid_planner.features.normalization import ObservationNormalizer, StateNormalizer
from rapid_planner.geometry.angles import xyh_from_xycs
from rapid_planner.models.diffusion_planner.checkpoint_io import LoadedTeacher, load_teacher, save_teacher
from rapid_planner.models.diffusion_planner.config import STATE_DIM, DiffusionPlannerConfig
from rapid_planner.models.diffusion_planner.model import DiffusionPlanner

Features = Mapping[str, Tensor]


class Teacher:
    """A `DiffusionPlanner` with its normalisers, on one device, in eval mode."""

    def __init__(self, model: DiffusionPlanner, observation_normalizer: ObservationNormalizer,
                 state_normalizer: StateNormalizer, device: Union[str, torch.device] = "cpu",
                 source: Optional[str] = None, metadata: Optional[Dict[str, Any]] = None):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.observation_normalizer = observation_normalizer
        self.state_normalizer = state_normalizer
        self.source = source
        self.metadata = dict(metadata or {})
        if state_normalizer.num_agents != self.config.num_decoded_agents:
            raise ValueError(f"state normaliser has {state_normalizer.num_agents} agent slots, the model decodes "
                             f"{self.config.num_decoded_agents}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_checkpoint(cls, path_or_dir: PathLike, device: Union[str, torch.device] = "cpu",
                        state_dict_key: str = "ema_state_dict", args_path: Optional[PathLike] = None) -> "Teacher":
        """Load an official checkpoint folder (args.json + model.pth; `state_dict_key` "ema_state_dict" or "model"),
        an official / bare .pth with args.json beside it, or our single-file checkpoint. Strict: see `checkpoint`."""
        loaded: LoadedTeacher = load_teacher(path_or_dir, state_dict_key=state_dict_key, args_path=args_path)
        return cls(loaded.model, loaded.observation_normalizer, loaded.state_normalizer, device, loaded.source,
                   loaded.metadata)

    @classmethod
    def untrained(cls, config: Optional[DiffusionPlannerConfig] = None, device: Union[str, torch.device] = "cpu",
                  seed: Optional[int] = None) -> "Teacher":
        """A freshly initialised teacher with the default normalisers (for tests and training from scratch)."""
        config = config or DiffusionPlannerConfig()
        if seed is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = DiffusionPlanner(config)
        else:
            model = DiffusionPlanner(config)
        return cls(model, ObservationNormalizer.default(), StateNormalizer.default(config.predicted_neighbor_num),
                   device)

    def save(self, path: PathLike, metadata: Optional[Mapping[str, Any]] = None) -> Path:
        """Write the teacher in our single-file format (weights + config + normalisers + metadata)."""
        meta = {**self.metadata, **dict(metadata or {})}
        return save_teacher(path, self.model, (self.observation_normalizer, self.state_normalizer), meta)

    @property
    def config(self) -> DiffusionPlannerConfig:
        return self.model.config

    # ------------------------------------------------------------------ the calls
    def _to_device(self, features: Features) -> Dict[str, Tensor]:
        return {k: v.to(self.device) if isinstance(v, Tensor) else v for k, v in features.items()}

    def normalize(self, raw_inputs: Features) -> Dict[str, Tensor]:
        """Raw ego-frame features -> normalised model inputs on the teacher's device (all-zero rows stay zero).
        Missing, mis-shaped or non-finite inputs raise a ValueError naming the key."""
        raw = self._to_device(raw_inputs)
        self.model.check_inputs(raw, check_finite=True)
        return self.observation_normalizer.normalize(raw)

    def encode(self, normalized: Features) -> Dict[str, Tensor]:
        """Normalised inputs -> encoder outputs ("encoding" [B,N,D], per-source tokens / masks / positions) plus
        "route_encoding" [B,D], "current_states" [B,P,4] and "neighbor_current_mask" [B,P-1] for the DiT."""
        self.model.check_inputs(normalized)
        out = dict(self.model.encode(normalized))
        out["route_encoding"] = self.model.route_encoding(normalized["route_lanes"])
        out["current_states"], out["neighbor_current_mask"] = self.model.current_states(normalized)
        return out

    def denoise(self, x: Tensor, t: Union[Tensor, float], encoded: Mapping[str, Tensor],
                inputs: Features) -> Tensor:
        """One DiT call: x_t [B,P,(F+1)*4] (or [B,P,F+1,4]) at t ([B] or scalar) -> x0 prediction (same shape)."""
        mask = encoded.get("neighbor_current_mask")
        if mask is None:
            mask = self.model.current_states(inputs)[1]
        return self.model.denoise(x, t, encoded["encoding"], inputs["route_lanes"], mask,
                                  route_encoding=encoded.get("route_encoding"))

    def denoiser(self, encoded: Mapping[str, Tensor], inputs: Features) -> Callable[[Tensor, Tensor], Tensor]:
        """`denoiser(x, t) -> x0` closed over one batch of scenes (the form the samplers take)."""
        return lambda x, t: self.denoise(x, t, encoded, inputs)

    def noise(self, batch: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """Unit Gaussian [B,P,F,4] as the official planner draws it (on the generator's device, default CPU)."""
        c = self.config
        device = generator.device if generator is not None else torch.device("cpu")
        shape = (batch, c.num_decoded_agents, c.future_len, STATE_DIM)
        return torch.randn(shape, generator=generator, device=device)

    @torch.no_grad()
    def sample(self, normalized: Features, noise: Optional[Tensor] = None,
               generator: Optional[torch.Generator] = None, *, steps: int = 10, order: int = 2,
               callback: Optional[Callable[[Dict[str, object]], None]] = None,
               encoded: Optional[Mapping[str, Tensor]] = None) -> Dict[str, Tensor]:
        """Official sampling (DPM-Solver++(2M), 10 log-SNR steps + denoise-to-zero = 11 DiT calls).

        Returns {"x0": normalised [B,P,F+1,4] (slot 0 = current states), "prediction": metres [B,P,F,4]
        (x, y, cos, sin), "encoded": the encoder outputs}. `noise` [B,P,F,4] unit Gaussian (drawn if None).
        """
        if self.config.diffusion_model_type != "x_start":
            raise NotImplementedError(f"sampling supports diffusion_model_type 'x_start' only, this checkpoint is "
                                      f"'{self.config.diffusion_model_type}'")
        encoded = encoded if encoded is not None else self.encode(normalized)
        current = encoded["current_states"]
        if noise is None:
            noise = self.noise(current.shape[0], generator)
        noise = noise.to(device=current.device, dtype=current.dtype)
        x0 = sample_teacher_x0(self.denoiser(encoded, normalized), current, noise, steps=steps, order=order,
                               callback=callback)
        prediction = self.state_normalizer.inverse(x0)[:, :, 1:]
        return {"x0": x0, "prediction": prediction, "encoded": encoded}

    @torch.no_grad()
    def plan(self, raw_inputs: Features, noise: Optional[Tensor] = None,
             generator: Optional[torch.Generator] = None,
             encoded: Optional[Mapping[str, Tensor]] = None) -> Tensor:
        """Raw features -> ego plan [B,F,3]: x, y (m, ego frame) and heading atan2(sin, cos) (rad). `encoded`: these
        scenes' encoder outputs when the caller has them already (see `sample`)."""
        ego = self.sample(self.normalize(raw_inputs), noise=noise, generator=generator,
                          encoded=encoded)["prediction"][:, 0]
        return xyh_from_xycs(ego)

    def __repr__(self) -> str:
        c = self.config
        return (f"Teacher(hidden_dim={c.hidden_dim}, depth={c.encoder_depth}/{c.decoder_depth}, "
                f"params={self.model.num_parameters():,}, device={self.device}, source={self.source!r})")
