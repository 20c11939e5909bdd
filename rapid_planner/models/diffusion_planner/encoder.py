"""DiffusionPlanner scene encoder: neighbour, static-object and lane encoders, position embedding, attention fusion.

Input: the normalised feature dict (see `rapid_planner.features.normalization`). Output: 107 tokens (32 neighbours,
5 static objects, 70 lanes for the default config) of width `hidden_dim`, plus each sub-encoder's tokens, padding
masks (True = padded slot) and 7-d positions. A padded slot is a row whose features are all exactly zero; padded
slots are not computed and get zero tokens, as in the official model.
"""
from __future__ import annotations

from typing import Dict, Tuple

import torch
import torch.nn as nn

from .config import AGENT_CHANNELS_MLP_DIM, AGENT_TOKENS_MLP_DIM, MLP_RATIO, POSITION_DIM, DiffusionPlannerConfig
from .layers import MixerBlock, Mlp, SelfAttentionBlock

EncoderOutput = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # tokens [B,N,D], padding mask [B,N], pos [B,N,7]


def all_zero(x: torch.Tensor) -> torch.Tensor:
    """True where the last axis of x is exactly zero everywhere (the official padding test)."""
    return ~(x != 0).any(dim=-1)


def _scatter_rows(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Place `values` [n, D] at the True positions of `valid` [...] in a zero tensor [..., D]."""
    out = values.new_zeros(valid.shape + values.shape[-1:])
    out[valid] = values
    return out


class AgentFusionEncoder(nn.Module):
    """Neighbour histories [B, A, T, 11] -> tokens: per-step MLP, across-time MLP, mixer blocks, mean, + type."""

    def __init__(self, time_len: int, hidden_dim: int, depth: int, drop: float,
                 tokens: int = AGENT_TOKENS_MLP_DIM, channels: int = AGENT_CHANNELS_MLP_DIM):
        super().__init__()
        self.type_emb = nn.Linear(3, channels)
        self.channel_pre_project = Mlp(8 + 1, channels, channels)
        self.token_pre_project = Mlp(time_len, tokens, tokens)
        self.blocks = nn.ModuleList([MixerBlock(tokens, channels, drop) for _ in range(depth)])
        self.norm = nn.LayerNorm(channels)
        self.emb_project = Mlp(channels, hidden_dim, hidden_dim, drop=drop)

    def forward(self, neighbors: torch.Tensor) -> EncoderOutput:
        agent_type = neighbors[:, :, -1, 8:11]  # one-hot of the current step
        x = neighbors[..., :8]
        pos = x[:, :, -1, :POSITION_DIM].clone()
        pos[..., 4:] = torch.tensor([1.0, 0.0, 0.0], dtype=pos.dtype, device=pos.device)  # type: neighbour
        step_invalid = all_zero(x)  # [B, A, T]
        agent_invalid = step_invalid.all(dim=-1)  # [B, A]
        x = torch.cat([x, (~step_invalid).to(x.dtype).unsqueeze(-1)], dim=-1)
        valid = ~agent_invalid
        h = self.channel_pre_project(x[valid])  # [n, T, C]
        h = self.token_pre_project(h.transpose(1, 2)).transpose(1, 2)  # [n, tokens, C]
        for block in self.blocks:
            h = block(h)
        h = h.mean(dim=1) + self.type_emb(agent_type[valid])
        h = self.emb_project(self.norm(h))
        return _scatter_rows(h, valid), agent_invalid, pos


class StaticFusionEncoder(nn.Module):
    """Static objects [B, S, 10] -> tokens by one MLP on the valid rows."""

    def __init__(self, state_dim: int, hidden_dim: int, drop: float):
        super().__init__()
        self.projection = Mlp(state_dim, hidden_dim, hidden_dim, drop=drop)

    def forward(self, static: torch.Tensor) -> EncoderOutput:
        pos = static[..., :POSITION_DIM].clone()
        pos[..., 4:] = torch.tensor([0.0, 1.0, 0.0], dtype=pos.dtype, device=pos.device)  # type: static object
        invalid = all_zero(static)
        valid = ~invalid
        return _scatter_rows(self.projection(static[valid]), valid), invalid, pos


class LaneFusionEncoder(nn.Module):
    """Lanes [B, L, V, 12] -> tokens: per-point MLP, across-points MLP, mixer blocks, mean, + speed limit + light."""

    def __init__(self, lane_len: int, hidden_dim: int, depth: int, drop: float,
                 tokens: int = AGENT_TOKENS_MLP_DIM, channels: int = AGENT_CHANNELS_MLP_DIM):
        super().__init__()
        self.lane_len = lane_len
        self.speed_limit_emb = nn.Linear(1, channels)
        self.unknown_speed_emb = nn.Embedding(1, channels)
        self.traffic_emb = nn.Linear(4, channels)
        self.channel_pre_project = Mlp(8, channels, channels)
        self.token_pre_project = Mlp(lane_len, tokens, tokens)
        self.blocks = nn.ModuleList([MixerBlock(tokens, channels, drop) for _ in range(depth)])
        self.norm = nn.LayerNorm(channels)
        self.emb_project = Mlp(channels, hidden_dim, hidden_dim, drop=drop)

    def forward(self, lanes: torch.Tensor, speed_limit: torch.Tensor, has_speed_limit: torch.Tensor) -> EncoderOutput:
        traffic = lanes[:, :, 0, 8:12]  # traffic-light one-hot of point 0
        x = lanes[..., :8]
        pos = x[:, :, self.lane_len // 2, :POSITION_DIM].clone()  # middle point
        heading = torch.atan2(pos[..., 3], pos[..., 2])
        pos[..., 2] = torch.cos(heading)
        pos[..., 3] = torch.sin(heading)
        pos[..., 4:] = torch.tensor([0.0, 0.0, 1.0], dtype=pos.dtype, device=pos.device)  # type: lane
        lane_invalid = all_zero(x).all(dim=-1)  # [B, L]
        valid = ~lane_invalid
        h = self.channel_pre_project(x[valid])
        h = self.token_pre_project(h.transpose(1, 2)).transpose(1, 2)
        for block in self.blocks:
            h = block(h)
        h = h.mean(dim=1)
        has = has_speed_limit[valid].reshape(-1, 1).bool()
        speed = torch.where(has, self.speed_limit_emb(speed_limit[valid].reshape(-1, 1)), self.unknown_speed_emb.weight)
        h = h + speed + self.traffic_emb(traffic[valid])
        h = self.emb_project(self.norm(h))
        return _scatter_rows(h, valid), lane_invalid, pos


class FusionEncoder(nn.Module):
    """Self-attention over all scene tokens, then LayerNorm. Token 0 is always attendable (no all-masked rows)."""

    def __init__(self, hidden_dim: int, num_heads: int, depth: int, drop: float):
        super().__init__()
        self.blocks = nn.ModuleList(
            [SelfAttentionBlock(hidden_dim, num_heads, drop=drop, mlp_ratio=MLP_RATIO) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(hidden_dim)

    def forward(self, x: torch.Tensor, padding_mask: torch.Tensor) -> torch.Tensor:
        mask = padding_mask.clone()
        mask[:, 0] = False
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)


class SceneEncoder(nn.Module):
    """All sub-encoders + position embedding + fusion (the official `Encoder`)."""

    def __init__(self, config: DiffusionPlannerConfig):
        super().__init__()
        c = config
        self.hidden_dim = c.hidden_dim
        self.neighbor_encoder = AgentFusionEncoder(c.time_len, c.hidden_dim, c.encoder_depth, c.encoder_drop_path_rate)
        self.static_encoder = StaticFusionEncoder(c.static_objects_state_dim, c.hidden_dim, c.encoder_drop_path_rate)
        self.lane_encoder = LaneFusionEncoder(c.lane_len, c.hidden_dim, c.encoder_depth, c.encoder_drop_path_rate)
        self.fusion = FusionEncoder(c.hidden_dim, c.num_heads, c.encoder_depth, c.encoder_drop_path_rate)
        self.pos_emb = nn.Linear(POSITION_DIM, c.hidden_dim)

    def forward(self, inputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        n_enc, n_mask, n_pos = self.neighbor_encoder(inputs["neighbor_agents_past"])
        s_enc, s_mask, s_pos = self.static_encoder(inputs["static_objects"])
        l_enc, l_mask, l_pos = self.lane_encoder(
            inputs["lanes"], inputs["lanes_speed_limit"], inputs["lanes_has_speed_limit"]
        )
        tokens = torch.cat([n_enc, s_enc, l_enc], dim=1)
        mask = torch.cat([n_mask, s_mask, l_mask], dim=1)
        pos = torch.cat([n_pos, s_pos, l_pos], dim=1)
        tokens = tokens + _scatter_rows(self.pos_emb(pos[~mask]), ~mask)
        return {
            "neighbor_encoding": n_enc, "neighbor_mask": n_mask, "neighbor_pos": n_pos,
            "static_encoding": s_enc, "static_mask": s_mask, "static_pos": s_pos,
            "lane_encoding": l_enc, "lane_mask": l_mask, "lane_pos": l_pos,
            "encoding_mask": mask,
            "encoding": self.fusion(tokens, mask),
        }
