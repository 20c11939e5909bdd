"""DiffusionPlanner scene encoder: neighbour, static-object and lane encoders, position embedding, attention fusion.

Input: the normalised feature dict (see `rapid_planner.features.normalization`). Output: 107 tokens (32 neighbours,
5 static objects, 70 lanes for the default config) of width `hidden_dim`, plus each sub-encoder's tokens, padding
masks (True = padded slot) and 7-d positions. A padded slot is a row whose features are all exactly zero; padded
slots get zero tokens, as in the official model.

Speed (the numbers are the official model's, same state dict):
- The neighbour / lane mixers run token-major: activations [tokens, rows, channels], contiguous, so channel Linears
  act on the last axis and token Linears on the first (`layers.linear_leading`) with no transposed copies.
- Rows: on CPU the valid rows are gathered once per sub-encoder (one `nonzero`, `index_select`, `index_copy`), so
  padded slots cost nothing. On CUDA a boolean gather forces a host sync per sub-encoder, so all rows are computed
  densely and padded ones zeroed with `torch.where` (no sync). `ROW_MODE` overrides the choice ("gather" / "dense").
  Static objects and the position embedding are always dense (a few rows of a small MLP / Linear).
- Cache blocking: without autograd on the CPU, the neighbour / lane mixers run `BLOCK_ROWS` rows (agents / lanes)
  at a time through the whole mixer stack (`_mix_blocked`). Rows are independent until the mean over tokens, and one
  block's activations ([tokens, BLOCK_ROWS, channels]) stay in a core's L2 cache, where the whole scene's do not, so
  the memory-bound ops around the matmuls (bias, GELU, layer norm, residual adds) read from cache. Each row goes
  through the same operations; only the matmul kernels' summation order may differ with the block shape (float32
  round-off). With autograd (training) and on CUDA all rows form one block.
- The last mixer block averages over tokens before its final channel Linear when dropout is inactive
  (`MixerBlock.forward_token_major_mean`). The float32 outputs differ from the official ones by summation order only
  (about 2e-6 on the default fixture; float64 agrees to 1e-10).
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch
import torch.nn as nn

from .config import AGENT_CHANNELS_MLP_DIM, AGENT_TOKENS_MLP_DIM, MLP_RATIO, POSITION_DIM, DiffusionPlannerConfig
from .layers import MixerBlock, Mlp, SelfAttentionBlock, mlp_leading

EncoderOutput = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # tokens [B,N,D], padding mask [B,N], pos [B,N,7]


def all_zero(x: torch.Tensor) -> torch.Tensor:
    """True where the last axis of x is exactly zero everywhere (the official padding test)."""
    return ~(x != 0).any(dim=-1)


ROW_MODE = "auto"  # valid-row handling of the mixer encoders: "auto" (dense on CUDA, gather on CPU), "gather", "dense"


BLOCK_ROWS = 32  # rows per cache block of the mixer encoders (CPU, no autograd); 0 = all rows in one block


def dense_rows(x: torch.Tensor) -> bool:
    """Whether the valid rows of x are handled densely (see `ROW_MODE`)."""
    if ROW_MODE not in ("auto", "gather", "dense"):
        raise ValueError(f"encoder.ROW_MODE must be 'auto', 'gather' or 'dense', got {ROW_MODE!r}")
    return ROW_MODE == "dense" or (ROW_MODE == "auto" and x.is_cuda)


def _valid_index(valid: torch.Tensor, dense: bool) -> Optional[torch.Tensor]:
    """Flat indices of the valid rows (one `nonzero`), or None on the dense path (every row)."""
    return None if dense else valid.reshape(-1).nonzero().squeeze(1)


def _take_rows(x: torch.Tensor, index: Optional[torch.Tensor]) -> torch.Tensor:
    """x [B, S, ...] -> rows [n, ...]: the indexed rows, or all B*S rows when `index` is None."""
    x = x.reshape((-1,) + x.shape[2:])
    return x if index is None else x.index_select(0, index)


def _put_rows(values: torch.Tensor, valid: torch.Tensor, index: Optional[torch.Tensor]) -> torch.Tensor:
    """Rows [n, D] back to [B, S, D] with zeros at the padded slots (inverse of `_take_rows`)."""
    shape = valid.shape + values.shape[-1:]
    if index is None:
        return torch.where(valid.reshape(-1, 1), values, values.new_zeros(())).view(shape)
    return values.new_zeros(valid.numel(), values.shape[-1]).index_copy(0, index, values).view(shape)


def _set_type(pos: torch.Tensor, k: int) -> None:
    """Write the token-type one-hot (neighbour 0, static 1, lane 2) into pos[..., 4:7] (scalar fills: no upload)."""
    pos[..., 4:].zero_()
    pos[..., 4 + k].fill_(1.0)


def _mix(rows: torch.Tensor, channel_pre_project: Mlp, token_pre_project: Mlp, blocks: nn.ModuleList) -> torch.Tensor:
    """Token-major mixer stack: rows [T, n, F] -> per-step MLP, across-steps MLP, mixer blocks -> mean [n, C]."""
    h = mlp_leading(token_pre_project, channel_pre_project(rows))  # [tokens, n, C]
    if len(blocks) == 0:
        return h.mean(dim=0)
    for block in blocks[:-1]:
        h = block.forward_token_major(h)
    return blocks[-1].forward_token_major_mean(h)


def block_rows(x: torch.Tensor) -> int:
    """Rows per cache block for the mixer input x: `BLOCK_ROWS` on the CPU without autograd, else all rows."""
    if not isinstance(BLOCK_ROWS, int) or BLOCK_ROWS < 0:
        raise ValueError(f"encoder.BLOCK_ROWS must be an int >= 0, got {BLOCK_ROWS!r}")
    if x.is_cuda or torch.is_grad_enabled() or BLOCK_ROWS == 0:
        return 0
    return BLOCK_ROWS


def _mix_blocked(rows: torch.Tensor, token_major, channel_pre_project: Mlp, token_pre_project: Mlp,
                 blocks: nn.ModuleList) -> torch.Tensor:
    """`_mix` of `token_major(rows[i:j])` for each cache block of rows [n, ...] -> [n, C] (see `BLOCK_ROWS`).

    `token_major` turns a block of rows [m, T, F] into the mixer input [T, m, F'] (contiguous)."""
    size = block_rows(rows)
    n = rows.shape[0]
    if size == 0 or n <= size:
        return _mix(token_major(rows), channel_pre_project, token_pre_project, blocks)
    return torch.cat([_mix(token_major(rows[i:i + size]), channel_pre_project, token_pre_project, blocks)
                      for i in range(0, n, size)])


def _agent_steps(rows: torch.Tensor) -> torch.Tensor:
    """Neighbour rows [m, T, 11] -> mixer input [T, m, 9]: the 8 state features and a step-valid flag."""
    x = rows.transpose(0, 1)[..., :8]
    return torch.cat([x, (x != 0).any(dim=-1, keepdim=True).to(x.dtype)], dim=-1)


def _lane_points(rows: torch.Tensor) -> torch.Tensor:
    """Lane rows [m, V, 12] -> mixer input [V, m, 8]: the point features without the traffic-light one-hot."""
    return rows.transpose(0, 1)[..., :8].contiguous()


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
        pos = neighbors[:, :, -1, :POSITION_DIM].clone()
        _set_type(pos, 0)  # type: neighbour
        agent_invalid = all_zero(neighbors[..., :8]).all(dim=-1)  # [B, A]
        valid = ~agent_invalid
        index = _valid_index(valid, dense_rows(neighbors))
        rows = _take_rows(neighbors, index)  # [n, T, 11]
        agent_type = rows[:, -1, 8:11]  # one-hot of the current step
        h = _mix_blocked(rows, _agent_steps, self.channel_pre_project, self.token_pre_project, self.blocks)
        h = self.emb_project(self.norm(h + self.type_emb(agent_type)))
        return _put_rows(h, valid, index), agent_invalid, pos


class StaticFusionEncoder(nn.Module):
    """Static objects [B, S, 10] -> tokens by one MLP (every row; padded rows zeroed after)."""

    def __init__(self, state_dim: int, hidden_dim: int, drop: float):
        super().__init__()
        self.projection = Mlp(state_dim, hidden_dim, hidden_dim, drop=drop)

    def forward(self, static: torch.Tensor) -> EncoderOutput:
        pos = static[..., :POSITION_DIM].clone()
        _set_type(pos, 1)  # type: static object
        invalid = all_zero(static)
        return _put_rows(self.projection(static.reshape(-1, static.shape[-1])), ~invalid, None), invalid, pos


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
        x = lanes[..., :8]
        pos = x[:, :, self.lane_len // 2, :POSITION_DIM].clone()  # middle point
        heading = torch.atan2(pos[..., 3], pos[..., 2])
        pos[..., 2] = torch.cos(heading)
        pos[..., 3] = torch.sin(heading)
        _set_type(pos, 2)  # type: lane
        lane_invalid = all_zero(x).all(dim=-1)  # [B, L]
        valid = ~lane_invalid
        index = _valid_index(valid, dense_rows(lanes))
        rows = _take_rows(lanes, index)  # [n, V, 12]
        h = _mix_blocked(rows, _lane_points, self.channel_pre_project, self.token_pre_project, self.blocks)
        has = _take_rows(has_speed_limit, index).reshape(-1, 1).bool()
        speed_limit = _take_rows(speed_limit, index).reshape(-1, 1)
        speed = torch.where(has, self.speed_limit_emb(speed_limit), self.unknown_speed_emb.weight)
        h = h + speed + self.traffic_emb(rows[:, 0, 8:12])  # traffic-light one-hot of point 0
        h = self.emb_project(self.norm(h))
        return _put_rows(h, valid, index), lane_invalid, pos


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
        tokens = tokens + torch.where(mask.unsqueeze(-1), 0.0, self.pos_emb(pos))
        return {
            "neighbor_encoding": n_enc, "neighbor_mask": n_mask, "neighbor_pos": n_pos,
            "static_encoding": s_enc, "static_mask": s_mask, "static_pos": s_pos,
            "lane_encoding": l_enc, "lane_mask": l_mask, "lane_pos": l_pos,
            "encoding_mask": mask,
            "encoding": self.fusion(tokens, mask),
        }
