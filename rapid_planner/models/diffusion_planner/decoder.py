"""DiffusionPlanner decoder: the DiT denoiser with its route encoder and time embedding.

The DiT maps noisy joint trajectories x_t [B, P, (F+1)*4] (ego + predicted neighbours, current + F future states of
x, y, cos, sin, normalised) at diffusion time t in [0, 1] to the x0 prediction (diffusion_model_type "x_start"),
conditioned on y = route encoding + time embedding (adaLN) and cross-attending to the scene encoding.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn

from .config import (DIT_PREPROJ_HIDDEN, MLP_RATIO, ROUTE_CHANNELS_MLP_DIM, ROUTE_TOKENS_MLP_DIM, TIME_FREQUENCIES,
                     DiffusionPlannerConfig)
from .encoder import all_zero, dense_rows
from .layers import DiTBlock, FinalLayer, MixerBlock, Mlp

# VP-SDE with linear beta(t) from 0.1 to 20 (used only by the "score" parameterisation's output scaling).
VP_BETA_MIN, VP_BETA_MAX = 0.1, 20.0


def vp_marginal_std(t: torch.Tensor) -> torch.Tensor:
    """sigma(t) of the linear VP-SDE: sqrt(1 - exp(-0.5 t^2 (b1 - b0) - t b0))."""
    log_mean = -0.25 * t ** 2 * (VP_BETA_MAX - VP_BETA_MIN) - 0.5 * t * VP_BETA_MIN
    return torch.sqrt(1.0 - torch.exp(2.0 * log_mean))


class RouteEncoder(nn.Module):
    """Route lanes [B, R, V, 12] -> one vector [B, D]; a batch entry without any route point gets zeros.

    Only (x, y, dx, dy) are used; the R*V points are flattened into one sequence, projected per point, then across
    points to 32 tokens, one mixer block, mean, LayerNorm, MLP.
    """

    def __init__(self, route_num: int, lane_len: int, hidden_dim: int, drop: float,
                 tokens: int = ROUTE_TOKENS_MLP_DIM, channels: int = ROUTE_CHANNELS_MLP_DIM):
        super().__init__()
        self.channel_pre_project = Mlp(4, channels, channels)
        self.token_pre_project = Mlp(route_num * lane_len, tokens, tokens)
        self.Mixer = MixerBlock(tokens, channels, drop)
        self.norm = nn.LayerNorm(channels)
        self.emb_project = Mlp(channels, hidden_dim, hidden_dim, drop=drop)

    def forward(self, route_lanes: torch.Tensor) -> torch.Tensor:
        x = route_lanes[..., :4]
        B, R, V, _ = x.shape
        has_route = ~all_zero(x).all(dim=-1).all(dim=-1)  # [B]
        dense = dense_rows(x)  # CUDA: every entry, zeroed after (a boolean gather would force a host sync)
        x = x.reshape(B, R * V, 4)
        h = self.channel_pre_project(x if dense else x[has_route])
        h = self.token_pre_project(h.transpose(1, 2)).transpose(1, 2)
        h = self.Mixer(h).mean(dim=1)
        h = self.emb_project(self.norm(h))
        if dense:
            return torch.where(has_route.unsqueeze(-1), h, h.new_zeros(()))
        out = h.new_zeros(B, h.shape[-1])
        out[has_route] = h
        return out


class TimestepEmbedder(nn.Module):
    """t [B] -> [B, D]: sinusoid of 256 frequencies (cos first, float32, raw t) then Linear -> SiLU -> Linear."""

    def __init__(self, hidden_dim: int, frequencies: int = TIME_FREQUENCIES, max_period: float = 10000.0):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(frequencies, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
        self.frequencies = frequencies
        self.max_period = max_period

    def sinusoid(self, t: torch.Tensor) -> torch.Tensor:
        half = self.frequencies // 2
        freqs = torch.exp(-math.log(self.max_period) * torch.arange(half, dtype=torch.float32) / half).to(t.device)
        args = t.float()[:, None] * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        if self.frequencies % 2:
            emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
        return emb

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.sinusoid(t).to(self.mlp[0].weight.dtype))


class DiT(nn.Module):
    """The denoiser: input MLP + agent embedding, DiT blocks conditioned on route + time, final layer."""

    def __init__(self, config: DiffusionPlannerConfig):
        super().__init__()
        c = config
        self.model_type = c.diffusion_model_type
        self.route_encoder = RouteEncoder(c.route_num, c.lane_len, c.hidden_dim, c.encoder_drop_path_rate)
        self.agent_embedding = nn.Embedding(2, c.hidden_dim)  # 0: ego, 1: neighbour
        self.preproj = Mlp(c.trajectory_dim, DIT_PREPROJ_HIDDEN, c.hidden_dim)
        self.t_embedder = TimestepEmbedder(c.hidden_dim)
        self.blocks = nn.ModuleList(
            [DiTBlock(c.hidden_dim, c.num_heads, c.decoder_drop_path_rate, MLP_RATIO) for _ in range(c.decoder_depth)]
        )
        self.final_layer = FinalLayer(c.hidden_dim, c.trajectory_dim)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cross_c: torch.Tensor, route_lanes: Optional[torch.Tensor],
                neighbor_current_mask: torch.Tensor, route_encoding: Optional[torch.Tensor] = None) -> torch.Tensor:
        """x [B,P,(F+1)*4], t [B], cross_c [B,N,D], route_lanes [B,R,V,12], neighbor_current_mask [B,P-1] (True =
        absent) -> [B,P,(F+1)*4]. `route_encoding` [B,D], when given, replaces `route_encoder(route_lanes)`."""
        B, P, _ = x.shape
        h = self.preproj(x)
        agent_ids = torch.ones(P, dtype=torch.long, device=x.device)
        agent_ids[0] = 0
        h = h + self.agent_embedding(agent_ids).unsqueeze(0)
        if route_encoding is None:
            route_encoding = self.route_encoder(route_lanes)
        y = route_encoding + self.t_embedder(t)
        padding = torch.cat([neighbor_current_mask.new_zeros(B, 1), neighbor_current_mask], dim=1).bool()
        for block in self.blocks:
            h = block(h, cross_c, y, padding)
        out = self.final_layer(h, y)
        if self.model_type == "score":
            return out / (vp_marginal_std(t)[:, None, None] + 1e-6)
        return out
