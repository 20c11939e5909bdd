"""`DiffusionPlanner`: the teacher network, state-dict compatible with the official `Diffusion_Planner`.

Keys read `encoder.encoder.<sub-encoder>...` and `decoder.decoder.dit...` exactly as in the released checkpoint (after
stripping the DDP prefix `module.`); `_Scope` exists only to reproduce that nesting. Sampling (DPM-Solver++ over
11 DiT calls) is not part of the network: see `rapid_planner.teacher.Teacher.sample`.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
import torch.nn as nn

from .config import STATE_DIM, DiffusionPlannerConfig
from .decoder import DiT
from .encoder import SceneEncoder, all_zero


class _Scope(nn.Module):
    """Holds one child under a given attribute name (only to nest state-dict keys like the official model)."""

    def __init__(self, **child: nn.Module):
        super().__init__()
        ((name, module),) = child.items()
        self.add_module(name, module)


def _basic_init(m: nn.Module) -> None:
    """Official base init: Xavier-uniform linears with zero bias, unit LayerNorms, N(0, 0.02) embeddings."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.normal_(m.weight, std=0.02)


class DiffusionPlanner(nn.Module):
    """Scene encoder + DiT denoiser. All inputs are normalised features (`ObservationNormalizer`)."""

    def __init__(self, config: Optional[DiffusionPlannerConfig] = None):
        super().__init__()
        self.config = config or DiffusionPlannerConfig()
        self.encoder = _Scope(encoder=SceneEncoder(self.config))
        self.decoder = _Scope(decoder=_Scope(dit=DiT(self.config)))
        self.reset_parameters()

    # ------------------------------------------------------------------ parts
    @property
    def scene_encoder(self) -> SceneEncoder:
        return self.encoder.encoder

    @property
    def dit(self) -> DiT:
        return self.decoder.decoder.dit

    def reset_parameters(self) -> None:
        """The official initialisation; adaLN and the last projection are zero, so an untrained DiT outputs 0."""
        enc, dit = self.scene_encoder, self.dit
        self.encoder.apply(_basic_init)
        for w in (enc.pos_emb.weight, enc.neighbor_encoder.type_emb.weight, enc.lane_encoder.speed_limit_emb.weight,
                  enc.lane_encoder.traffic_emb.weight):
            nn.init.normal_(w, std=0.02)
        self.decoder.apply(_basic_init)
        nn.init.normal_(dit.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(dit.t_embedder.mlp[2].weight, std=0.02)
        zero = [b.adaLN_modulation[-1] for b in dit.blocks]
        zero += [dit.final_layer.adaLN_modulation[-1], dit.final_layer.proj[-1]]
        for layer in zero:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    # ------------------------------------------------------------------ the calls
    def encode(self, inputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Normalised features -> {"encoding" [B,N,D], "encoding_mask" [B,N], and per sub-encoder
        "<neighbor|static|lane>_<encoding|mask|pos>"} (masks True = padded slot)."""
        return self.scene_encoder(inputs)

    def route_encoding(self, route_lanes: torch.Tensor) -> torch.Tensor:
        """Route lanes [B,R,V,12] (normalised) -> [B,D]; zeros for an entry without route."""
        return self.dit.route_encoder(route_lanes)

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """Diffusion time t [B] in [0,1] -> [B,D]."""
        return self.dit.t_embedder(t)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, encoding: torch.Tensor, route_lanes: Optional[torch.Tensor],
                neighbor_current_mask: torch.Tensor, route_encoding: Optional[torch.Tensor] = None) -> torch.Tensor:
        """One DiT call: noisy x_t [B,P,(F+1)*4] (or [B,P,F+1,4]) at t ([B] or scalar) -> x0 prediction, same shape.

        `route_encoding` (from `route_encoding(route_lanes)`) may be passed to skip the route encoder, e.g. when the
        same scene is denoised repeatedly; the result is identical.
        """
        shape = x.shape
        B = shape[0]
        x = x.reshape(B, shape[1], -1)
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.dim() == 0:
            t = t.expand(B)
        out = self.dit(x, t, encoding, route_lanes, neighbor_current_mask, route_encoding=route_encoding)
        return out.reshape(shape)

    def current_states(self, inputs: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """Normalised features -> (current states [B,P,4] of ego + predicted neighbours, neighbour_current_mask
        [B,P-1], True where the neighbour slot is empty now)."""
        ego = inputs["ego_current_state"][:, None, :STATE_DIM]
        neighbors = inputs["neighbor_agents_past"][:, : self.config.predicted_neighbor_num, -1, :STATE_DIM]
        return torch.cat([ego, neighbors], dim=1), all_zero(neighbors)

    def forward(self, inputs: Dict[str, torch.Tensor], x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Training call: encode the scene and denoise x_t [B,P,(F+1)*4] at t [B] -> x0 prediction."""
        encoding = self.encode(inputs)["encoding"]
        _, mask = self.current_states(inputs)
        return self.denoise(x, t, encoding, inputs["route_lanes"], mask)

    # ------------------------------------------------------------------ helpers
    def input_shapes(self) -> Dict[str, Tuple[int, ...]]:
        """Per-sample shape of every input the network reads (the batch axis comes first)."""
        c = self.config
        return {
            "ego_current_state": (10,),
            "neighbor_agents_past": (c.agent_num, c.time_len, c.agent_state_dim),
            "static_objects": (c.static_objects_num, c.static_objects_state_dim),
            "lanes": (c.lane_num, c.lane_len, c.lane_state_dim),
            "lanes_speed_limit": (c.lane_num, 1),
            "lanes_has_speed_limit": (c.lane_num, 1),
            "route_lanes": (c.route_num, c.lane_len, c.route_state_dim),
        }

    def check_inputs(self, inputs: Dict[str, torch.Tensor], check_finite: bool = False) -> None:
        """Raise a ValueError naming the key when an input is missing, mis-shaped or (optionally) not finite."""
        batch = None
        for key, shape in self.input_shapes().items():
            if key not in inputs:
                raise ValueError(f"missing input '{key}' (expected [B, {', '.join(map(str, shape))}])")
            x = inputs[key]
            if not isinstance(x, torch.Tensor) or tuple(x.shape[1:]) != shape:
                got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"input '{key}' has shape {got}, expected [B, {', '.join(map(str, shape))}] "
                                 f"for this model config")
            if batch is None:
                batch = x.shape[0]
            elif x.shape[0] != batch:
                raise ValueError(f"input '{key}' has batch size {x.shape[0]}, other inputs {batch}")
            if check_finite and x.is_floating_point() and not bool(torch.isfinite(x).all()):
                raise ValueError(f"input '{key}' contains NaN or inf")

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
