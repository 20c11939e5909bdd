"""Ego vehicle geometry (nuPlan's Chrysler Pacifica) and the batched ego-state layout shared by the simulators.

The ego pose is the *rear axle* everywhere (nuPlan convention); the box centre lies `rear_axle_to_center` ahead of it.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


@dataclass(frozen=True)
class VehicleParameters:
    """Rigid-body dimensions of the ego vehicle (defaults: nuPlan's `get_pacifica_parameters()`)."""

    width: float = 1.1485 * 2.0  # [m] box width
    front_length: float = 4.049  # [m] rear axle to front bumper
    rear_length: float = 1.127  # [m] rear axle to rear bumper
    wheel_base: float = 3.089  # [m] distance between the axles
    cog_position_from_rear_axle: float = 1.67  # [m] rear axle to centre of gravity
    height: float = 1.777  # [m] box height

    @property
    def length(self) -> float:
        """[m] bumper-to-bumper length."""
        return self.front_length + self.rear_length

    @property
    def half_width(self) -> float:
        return self.width / 2.0

    @property
    def half_length(self) -> float:
        return self.length / 2.0

    @property
    def rear_axle_to_center(self) -> float:
        """[m] distance from the rear axle forward to the box centre (1.461 m for the Pacifica)."""
        return self.half_length - self.rear_length


def pacifica() -> VehicleParameters:
    """The nuPlan ego vehicle."""
    return VehicleParameters()


class EgoStateIndex(IntEnum):
    """Column layout of a batched ego-state tensor `[..., len(EgoStateIndex)]` (rear-axle reference, body frame)."""

    X = 0  # [m] rear-axle x (global)
    Y = 1  # [m] rear-axle y (global)
    HEADING = 2  # [rad] heading
    VELOCITY_X = 3  # [m/s] longitudinal rear-axle velocity
    VELOCITY_Y = 4  # [m/s] lateral rear-axle velocity (always 0 in the kinematic bicycle)
    ACCELERATION_X = 5  # [m/s²] longitudinal rear-axle acceleration
    ACCELERATION_Y = 6  # [m/s²] lateral rear-axle acceleration
    STEERING_ANGLE = 7  # [rad] front-wheel steering angle
    STEERING_RATE = 8  # [rad/s] front-wheel steering rate
    ANGULAR_VELOCITY = 9  # [rad/s] yaw rate
    ANGULAR_ACCELERATION = 10  # [rad/s²] yaw acceleration


EGO_STATE_DIM = len(EgoStateIndex)
