"""Scenario tags for the expert egos, with real nuPlan scenario type names, from what the simulation recorded.

Each rule marks frames (20 Hz) of one ego; a tag row is written per marked frame (nuPlan tags lidar_pcs the same
way) and carries the lead agent for the tags that are about a lead.
"""
from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

from rapid_planner.data.synthetic.town import Town
from rapid_planner.data.synthetic.traffic import BICYCLE, FOLLOW, LIGHT, PEDESTRIAN, RED, VEHICLE, YIELD_PED

# Types the generator guarantees (the list); the others are extras.
REQUIRED_TYPES = [
    "following_lane_with_lead", "stopping_with_lead", "starting_left_turn", "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal", "changing_lane", "stationary_in_traffic",
    "waiting_for_pedestrian_to_cross", "near_multiple_vehicles", "high_magnitude_speed", "low_magnitude_speed",
]
EXTRA_TYPES = ["following_lane_without_lead", "on_intersection", "on_traffic_light_intersection",
               "stationary_at_traffic_light_without_lead", "stationary_at_traffic_light_with_lead", "behind_bike",
               "stationary"]

HIGH_SPEED_MPS = 11.0  # high_magnitude_speed above this
LOW_SPEED_MPS = (0.3, 2.8)  # low_magnitude_speed inside this range
STARTING_WINDOW = 10  # frames before and after entering an intersection tagged "starting_*"


def ego_tags(town: Town, ego: Dict[str, np.ndarray], first: int, last: int) -> List[Tuple[int, str, int]]:
    """(frame, scenario type, lead object id or −1) for one ego's arrays (`SimRecord.ego[k][i]`), restricted to
    frames in [first, last]."""
    v, a = ego["v"], ego["a"]
    seg = ego["segment"].astype(int)
    conn = np.array([town.lanes[s].is_connector for s in seg])
    signal = np.array([town.lanes[s].signalised for s in seg])
    lead_kind, gap, lead_v, reason = ego["lead_kind"], ego["lead_gap"], ego["lead_v"], ego["reason"]
    lead_id = ego["lead_id"]
    veh_lead = (lead_kind == VEHICLE) | (lead_kind == BICYCLE)
    rules = {
        "following_lane_with_lead": ~conn & ~ego["changing"] & (v > 2.0) & veh_lead & (gap < 35.0) & (lead_v > 1.0),
        "following_lane_without_lead": ~conn & (v > 3.0) & ~(np.isfinite(gap) & (gap < 60.0)),
        "stopping_with_lead": (a < -0.6) & (v > 0.3) & (v < 8.0) & veh_lead & (gap < 25.0) & (reason == FOLLOW),
        "stationary_in_traffic": (v < 0.1) & veh_lead & (gap < 8.0),
        "stationary": v < 0.1,
        "stationary_at_traffic_light_without_lead": (v < 0.1) & (reason == LIGHT),
        "stationary_at_traffic_light_with_lead": (v < 0.1) & veh_lead & (gap < 8.0) & (ego["light"] == RED) &
                                                 (ego["light_gap"] < 40.0),
        "changing_lane": ego["changing"].astype(bool),
        "waiting_for_pedestrian_to_cross": (reason == YIELD_PED) & (v < 5.0) & (lead_kind == PEDESTRIAN) &
                                           (gap < 20.0),
        "near_multiple_vehicles": ego["near_vehicles"] >= 6,
        "high_magnitude_speed": v > HIGH_SPEED_MPS,
        "low_magnitude_speed": (v > LOW_SPEED_MPS[0]) & (v < LOW_SPEED_MPS[1]),
        "on_intersection": conn,
        "on_traffic_light_intersection": conn & signal,
        "behind_bike": (lead_kind == BICYCLE) & (gap < 20.0),
    }
    with_lead = {"following_lane_with_lead", "stopping_with_lead", "stationary_in_traffic",
                 "stationary_at_traffic_light_with_lead", "waiting_for_pedestrian_to_cross", "behind_bike"}
    # Entering an intersection: the first frame on a connector after a lane.
    entering = np.nonzero(conn[1:] & ~conn[:-1])[0] + 1
    for name in ("starting_left_turn", "starting_right_turn", "starting_straight_traffic_light_intersection_traversal"):
        rules[name] = np.zeros(len(v), bool)
    for f in entering:
        lane = town.lanes[seg[f]]
        name = {"left": "starting_left_turn", "right": "starting_right_turn"}.get(lane.turn)
        if name is None and lane.signalised:
            name = "starting_straight_traffic_light_intersection_traversal"
        if name:
            rules[name][max(0, f - STARTING_WINDOW):f + STARTING_WINDOW + 1] = True
    out: List[Tuple[int, str, int]] = []
    window = np.zeros(len(v), bool)
    window[max(first, 0):last + 1] = True
    active = ego["active"].astype(bool)
    for name, mask in rules.items():
        for f in np.nonzero(mask & window & active)[0]:
            out.append((int(f), name, int(lead_id[f]) if name in with_lead else -1))
    out.sort()
    return out
