"""Configuration of the DiffusionPlanner teacher network (the model fields of the official `args.json`).

The field names are exactly the official `args.json` keys, so a checkpoint's file maps onto this dataclass key by key
(`checkpoint_io.read_args_json`). Sizes that the official code fixes regardless of the file (mixer widths,
DiT input-projection width, time-embedding frequencies, MLP ratio) are module constants, not fields.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict

from rapid_planner.checkpoint import config_from_dict

# Fixed in the official code regardless of args.json.
AGENT_TOKENS_MLP_DIM = 64  # neighbour / lane mixer: tokens after the across-time (across-points) projection
AGENT_CHANNELS_MLP_DIM = 128  # neighbour / lane mixer: channels per token
ROUTE_TOKENS_MLP_DIM = 32  # route mixer: tokens after the across-points projection
ROUTE_CHANNELS_MLP_DIM = 64  # route mixer: channels per token
DIT_PREPROJ_HIDDEN = 512  # hidden width of the DiT input MLP ((future_len+1)*4 -> 512 -> hidden_dim)
TIME_FREQUENCIES = 256  # size of the sinusoidal time embedding fed to the time MLP
MLP_RATIO = 4.0  # hidden width / model width of the attention-block MLPs
POSITION_DIM = 7  # position embedding input: x, y, cos, sin and a 3-way token-type one-hot
STATE_DIM = 4  # decoded state per step: x, y, cos, sin

# Row sizes the official feature layout fixes (see ../shared/notes/diffusion-planner.md, "Input features").
EGO_STATE_DIM = 10  # ego_current_state: x, y, cos, sin, vx, vy, ax, ay, steer, yaw rate


@dataclass
class DiffusionPlannerConfig:
    """Every model field of the official `args.json` (names unchanged)."""

    future_len: int = 80  # planned / predicted future steps (10 Hz, 8 s)
    time_len: int = 21  # neighbour history steps, current included (2 s at 10 Hz + now)
    agent_state_dim: int = 11  # neighbour row: x, y, cos, sin, vx, vy, width, length, 3-way type one-hot
    agent_num: int = 32  # neighbour slots in the encoder
    static_objects_state_dim: int = 10  # static row: x, y, cos, sin, width, length, 4-way type one-hot
    static_objects_num: int = 5  # static-object slots
    lane_len: int = 20  # points per lane polyline
    lane_state_dim: int = 12  # lane point: x, y, dx, dy, left - centre, right - centre, 4-way traffic light
    lane_num: int = 70  # lane slots
    route_len: int = 20  # points per route lane (the official route encoder uses lane_len for its size)
    route_state_dim: int = 12  # route lane point: same layout as lanes
    route_num: int = 25  # route-lane slots
    encoder_drop_path_rate: float = 0.1  # encoder dropout / drop-path rate (train mode only)
    decoder_drop_path_rate: float = 0.1  # DiT attention dropout rate (train mode only)
    encoder_depth: int = 3  # mixer blocks per sub-encoder and self-attention blocks in the fusion
    decoder_depth: int = 3  # DiT blocks
    num_heads: int = 6  # attention heads (fusion and DiT)
    hidden_dim: int = 192  # token width of encoder and DiT
    diffusion_model_type: str = "x_start"  # what the DiT predicts: "x_start" (x0) or "score"
    predicted_neighbor_num: int = 10  # neighbours decoded jointly with the ego (P = 1 + this)

    def __post_init__(self) -> None:
        if self.hidden_dim % self.num_heads != 0:
            raise ValueError(f"hidden_dim {self.hidden_dim} is not divisible by num_heads {self.num_heads}")
        if self.diffusion_model_type not in ("x_start", "score"):
            raise ValueError(f"diffusion_model_type must be 'x_start' or 'score', got {self.diffusion_model_type!r}")
        if self.predicted_neighbor_num > self.agent_num:
            raise ValueError(
                f"predicted_neighbor_num {self.predicted_neighbor_num} exceeds agent_num {self.agent_num}"
            )

    # ------------------------------------------------------------------ derived sizes
    @property
    def num_tokens(self) -> int:
        """Encoder tokens: neighbours, static objects, lanes."""
        return self.agent_num + self.static_objects_num + self.lane_num

    @property
    def num_decoded_agents(self) -> int:
        """P: the ego plus the predicted neighbours."""
        return 1 + self.predicted_neighbor_num

    @property
    def trajectory_dim(self) -> int:
        """Width of one decoded agent row: (current + future) steps x (x, y, cos, sin)."""
        return (self.future_len + 1) * STATE_DIM

    # ------------------------------------------------------------------ dict round trip
    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def field_names(cls) -> tuple:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "DiffusionPlannerConfig":
        """Build from a dict holding exactly the fields (extra or missing keys are an error)."""
        return config_from_dict(cls, d, require_all=True)

    # ------------------------------------------------------------------ presets
    @classmethod
    def default(cls) -> "DiffusionPlannerConfig":
        """The released configuration (6,042,628 parameters)."""
        return cls()

    @classmethod
    def tiny(cls) -> "DiffusionPlannerConfig":
        """The reference fixture's tiny configuration (for fast exactness tests)."""
        return cls(
            agent_num=6, static_objects_num=2, lane_num=8, route_num=3, encoder_depth=1, decoder_depth=1,
            num_heads=2, hidden_dim=32, predicted_neighbor_num=3,
        )

    @classmethod
    def small(cls) -> "DiffusionPlannerConfig":
        """A teacher that trains on a 2-core CPU in well under an hour on the synthetic dataset.

        Width 64, 4 heads, one block everywhere, and fewer scene slots (16 neighbours, 32 lanes, 10 route lanes; the
        feature builder reads these sizes from the config). The lane / agent mixers keep the official fixed widths
        (64 x 128), so the slot counts, not the width, set the encoder cost. Dropout is off: on CPU its random masks
        cost about a third of a training step. About 0.7 M parameters; one training step at batch 64 with every slot
        occupied takes about 2 s on 2 cores.
        """
        return cls(
            agent_num=16, lane_num=32, route_num=10, encoder_depth=1, decoder_depth=1, num_heads=4, hidden_dim=64,
            encoder_drop_path_rate=0.0, decoder_drop_path_rate=0.0,
        )


    @classmethod
    def medium(cls) -> "DiffusionPlannerConfig":
        """`small`'s scene slots (a feature cache of either serves both) at twice the width and depth: width 128,
        4 heads, two blocks everywhere, dropout off (the candidate against `small` in the val-loss-per-hour
        comparison of results/world/)."""
        return dataclasses.replace(cls.small(), encoder_depth=2, decoder_depth=2, hidden_dim=128)


PRESETS = {"default": DiffusionPlannerConfig.default, "tiny": DiffusionPlannerConfig.tiny,
           "small": DiffusionPlannerConfig.small, "medium": DiffusionPlannerConfig.medium}
