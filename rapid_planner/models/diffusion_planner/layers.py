"""Building blocks of the DiffusionPlanner network: MLP, mixer block, attention, drop path, DiT blocks.

Parameter names follow the official checkpoint (`fc1`/`fc2`, `in_proj_weight`, `adaLN_modulation.1`, ...), so the
modules compose into a state dict that loads the released weights without renaming.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F


class DropPath(nn.Module):
    """Stochastic depth: drop a whole residual branch per sample with probability `p` (train mode only)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        shape = (x.shape[0],) + (1,) * (x.dim() - 1)
        mask = x.new_empty(shape).bernoulli_(keep)
        return x * mask / keep


class Mlp(nn.Module):
    """Two linear layers `fc1` -> activation -> dropout -> `fc2` -> dropout (dropout in train mode only)."""

    def __init__(self, in_features: int, hidden_features: Optional[int] = None, out_features: Optional[int] = None,
                 approximate_gelu: bool = False, drop: float = 0.0):
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU(approximate="tanh" if approximate_gelu else "none")
        self.drop = nn.Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


def linear_leading(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """`linear` applied along the LEADING axis of x [T, N, C] -> [T', N, C], as one matrix product with no copy.

    Equals `linear(x.permute(1, 2, 0)).permute(2, 0, 1)`: W [T', T] @ x.view(T, N*C) + b[:, None]. The mixers keep
    their activations token-major ([tokens, rows, channels], contiguous), so the channel Linears act on the last axis
    and the token Linears on the first, and neither needs a transposed copy.
    """
    T, N, C = x.shape
    bias = linear.bias.unsqueeze(1) if linear.bias is not None else x.new_zeros(1, 1)
    return torch.addmm(bias, linear.weight, x.reshape(T, N * C)).view(linear.out_features, N, C)


def mlp_leading(mlp: "Mlp", x: torch.Tensor) -> torch.Tensor:
    """`mlp` (fc1 -> act -> drop -> fc2 -> drop) along the leading axis of x [T, N, C] (see `linear_leading`)."""
    return mlp.drop(linear_leading(mlp.fc2, mlp.drop(mlp.act(linear_leading(mlp.fc1, x)))))


class MixerBlock(nn.Module):
    """MLP-Mixer block on [N, tokens, channels]: token-mixing MLP, then channel-mixing MLP, both pre-norm residual.

    `forward_token_major` is the same block on the token-major layout [tokens, N, channels] (what the scene encoder
    uses: no transposed copies); `forward` keeps the official [N, tokens, channels] call.
    """

    def __init__(self, tokens: int, channels: int, drop: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(channels)
        self.channels_mlp = Mlp(channels, channels, drop=drop)
        self.norm2 = nn.LayerNorm(channels)
        self.tokens_mlp = Mlp(tokens, tokens, drop=drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.tokens_mlp(self.norm1(x).transpose(1, 2)).transpose(1, 2)
        return x + self.channels_mlp(self.norm2(x))

    def forward_token_major(self, x: torch.Tensor) -> torch.Tensor:
        """x [tokens, N, channels] (contiguous) -> same shape; the numbers of `forward` on x.transpose(0, 1)."""
        x = x + mlp_leading(self.tokens_mlp, self.norm1(x))
        return x + self.channels_mlp(self.norm2(x))

    def forward_token_major_mean(self, x: torch.Tensor) -> torch.Tensor:
        """`forward_token_major(x).mean(dim=0)` -> [N, channels]. Without active dropout the mean over tokens is
        taken before the last (linear) layer of the channel MLP, mean(fc2(g)) = fc2(mean(g)), which saves that
        layer's work on all but one token; with dropout active it is the plain block followed by the mean."""
        mlp = self.channels_mlp
        if self.training and mlp.drop.p > 0.0:
            return self.forward_token_major(x).mean(dim=0)
        x = x + mlp_leading(self.tokens_mlp, self.norm1(x))
        return x.mean(dim=0) + mlp.fc2(mlp.act(mlp.fc1(self.norm2(x))).mean(dim=0))


class MultiheadAttention(nn.Module):
    """Batch-first multi-head attention with the parameter layout of `torch.nn.MultiheadAttention`.

    `key_padding_mask` [B, S] is True where a key must be ignored (the torch convention). Attention-weight dropout
    applies in train mode only. On CUDA (or with `fused=True`) it uses `scaled_dot_product_attention`; on CPU an
    explicit softmax(q k^T / sqrt(d)) v, which is as fast at these sequence lengths and closer to the official numbers.
    """

    fused: bool = False  # class-wide switch: always use scaled_dot_product_attention

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.dim, self.num_heads, self.dropout = dim, num_heads, float(dropout)
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The torch defaults: Xavier-uniform input projection, zero input / output biases."""
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                key_padding_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        B, L, D = query.shape
        S = key.shape[1]
        h = self.num_heads
        w_q, w_k, w_v = self.in_proj_weight.chunk(3)
        b_q, b_k, b_v = self.in_proj_bias.chunk(3)
        if query is key and key is value:
            q, k, v = F.linear(query, self.in_proj_weight, self.in_proj_bias).chunk(3, dim=-1)
        elif key is value:
            q = F.linear(query, w_q, b_q)
            k, v = F.linear(key, self.in_proj_weight[D:], self.in_proj_bias[D:]).chunk(2, dim=-1)
        else:
            q, k, v = F.linear(query, w_q, b_q), F.linear(key, w_k, b_k), F.linear(value, w_v, b_v)
        q = q.view(B, L, h, D // h).transpose(1, 2)
        k = k.view(B, S, h, D // h).transpose(1, 2)
        v = v.view(B, S, h, D // h).transpose(1, 2)
        dropout = self.dropout if self.training else 0.0
        if self.fused or query.is_cuda:
            attn_mask = None if key_padding_mask is None else ~key_padding_mask.view(B, 1, 1, S)  # True = attend
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout)
        else:
            # softmax(q k^T / sqrt(d)) v with q scaled first: the operation order of torch's reference path, which
            # keeps CPU float32 results within ~1 ulp-scale noise of the official model.
            scores = torch.matmul(q * (D // h) ** -0.5, k.transpose(-2, -1))
            if key_padding_mask is not None:
                # adding 0 / -inf equals masked_fill(-inf) bit for bit, and a broadcast add is cheaper on CPU
                bias = scores.new_zeros(B, 1, 1, S).masked_fill_(key_padding_mask.view(B, 1, 1, S), float("-inf"))
                scores = scores + bias
            weights = torch.softmax(scores, dim=-1)
            if dropout > 0.0:
                weights = F.dropout(weights, p=dropout)
            out = torch.matmul(weights, v)
        return self.out_proj(out.transpose(1, 2).reshape(B, L, D))


class SelfAttentionBlock(nn.Module):
    """Encoder fusion block: `x + drop_path(attn(norm1(x), x, x))`, then `x + drop_path(mlp(norm2(x)))`.

    As in the official encoder, the query is normalised but keys and values are the un-normalised tokens.
    """

    def __init__(self, dim: int, num_heads: int, drop: float = 0.0, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiheadAttention(dim, num_heads, dropout=drop)
        self.drop_path = DropPath(drop)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), drop=drop)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x), x, x, key_padding_mask=key_padding_mask))
        return x + self.drop_path(self.mlp(self.norm2(x)))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: `x * (1 + scale) + shift`, shift / scale [B, D] broadcast over the tokens of x [B, P, D]."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    """DiT block with adaLN-Zero conditioning on y and cross-attention to the scene encoding.

    Self-attention and MLP are gated residuals modulated by y; the cross-attention and the second MLP replace x
    (no residual, no mask: the agents attend to every encoder token, padded ones included), as in the official model.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0, mlp_ratio: float = 4.0):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiheadAttention(dim, num_heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp1 = Mlp(dim, hidden, approximate_gelu=True)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.norm3 = nn.LayerNorm(dim)
        self.cross_attn = MultiheadAttention(dim, num_heads, dropout=dropout)
        self.norm4 = nn.LayerNorm(dim)
        self.mlp2 = Mlp(dim, hidden, approximate_gelu=True)

    def forward(self, x: torch.Tensor, context: torch.Tensor, y: torch.Tensor,
                key_padding_mask: torch.Tensor) -> torch.Tensor:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(y).chunk(6, dim=1)
        h = modulate(self.norm1(x), shift_msa, scale_msa)
        x = x + gate_msa.unsqueeze(1) * self.attn(h, h, h, key_padding_mask=key_padding_mask)
        h = modulate(self.norm2(x), shift_mlp, scale_mlp)
        x = x + gate_mlp.unsqueeze(1) * self.mlp1(h)
        x = self.cross_attn(self.norm3(x), context, context)
        return self.mlp2(self.norm4(x))


class FinalLayer(nn.Module):
    """DiT output head: adaLN-modulated LayerNorm, then LayerNorm -> Linear(4D) -> GELU(tanh) -> LayerNorm -> Linear."""

    def __init__(self, dim: int, out_dim: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(dim)
        self.proj = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.LayerNorm(4 * dim),
            nn.Linear(4 * dim, out_dim),
        )
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(y).chunk(2, dim=1)
        return self.proj(modulate(self.norm_final(x), shift, scale))
