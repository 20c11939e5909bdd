"""The synthetic world's towns: one layout per map location, each of a different character (`town.py` builds them).

Four seen towns, one per nuPlan location (logs of each in train, val and test), and one held-out town that no
training log comes from (a generalisation check). Distances in metres, speed limits in m/s (8.9 ≈ 20 mph,
11.2 ≈ 25 mph, 13.4 ≈ 30 mph, 15.6 ≈ 35 mph, 17.9 ≈ 40 mph).
"""
from __future__ import annotations

from typing import Dict

from rapid_planner.data.synthetic.town import JunctionSpec as J
from rapid_planner.data.synthetic.town import RoadSpec as R
from rapid_planner.data.synthetic.town import TownLayout

GRID_DOWNTOWN = TownLayout(
    name="grid_downtown",
    description="a grid of six signalised four-way junctions, two-lane avenues and one-lane streets, low limits",
    junctions=(J("A1", (0.0, 0.0)), J("A2", (170.0, 0.0)), J("A3", (340.0, 0.0)),
               J("B1", (0.0, 170.0)), J("B2", (170.0, 170.0)), J("B3", (340.0, 170.0))),
    roads=(R("A1.E", "A2.W", 2, 11.2, crosswalk=0.5), R("A2.E", "A3.W", 2, 11.2, crosswalk=0.6),
           R("B1.E", "B2.W", 2, 8.9, crosswalk=0.4), R("B2.E", "B3.W", 2, 8.9, crosswalk=0.5),
           R("A1.N", "B1.S", 1, 8.9), R("A2.N", "B2.S", 1, 8.9, crosswalk=0.5),
           R("A3.N", "B3.S", 1, 11.2, crosswalk=0.4),
           R("A1.W", None, 2, 13.4, stub=150.0), R("A1.S", None, 1, 11.2, stub=150.0),
           R("A2.S", None, 1, 8.9, stub=150.0, crosswalk=0.5), R("A3.E", None, 2, 13.4, stub=150.0),
           R("A3.S", None, 1, 11.2, stub=150.0), R("B1.W", None, 2, 11.2, stub=150.0, crosswalk=0.5),
           R("B1.N", None, 1, 8.9, stub=150.0), R("B2.N", None, 1, 8.9, stub=150.0),
           R("B3.N", None, 1, 11.2, stub=150.0), R("B3.E", None, 2, 11.2, stub=150.0)),
    carpark_road=0, rotation=0.35)

ARTERIAL = TownLayout(
    name="arterial",
    description="a bending two-lane arterial with two right-in/right-out merges, two signalised junctions and a "
                "curved loop road",
    junctions=(J("J1", (0.0, 0.0)), J("M1", (320.0, 0.0), "merge"), J("J2", (640.0, 0.0)),
               J("M2", (960.0, 0.0), "merge")),
    roads=(R("J1.E", "M1.W", 2, 13.4, crosswalk=0.5), R("M1.E", "J2.W", 2, 15.6, bend=18.0, crosswalk=0.5),
           R("J2.E", "M2.W", 2, 15.6, bend=-22.0, crosswalk=0.6), R("J1.N", "J2.N", 2, 13.4, crosswalk=0.15),
           R("M1.S", None, 1, 11.2), R("J1.W", None, 2, 17.9, crosswalk=0.5), R("J1.S", None, 1, 13.4),
           R("J2.S", None, 2, 13.4, crosswalk=0.5), R("M2.N", None, 1, 11.2), R("M2.E", None, 2, 17.9)),
    carpark_road=0, rotation=-0.2)

SUBURBAN = TownLayout(
    name="suburban",
    description="a loop of T-junctions, four stop-controlled and one signalised, one-lane curving streets",
    junctions=(J("T1", (0.0, 0.0), "stop"), J("T2", (260.0, 0.0)), J("T3", (520.0, 0.0), "stop"),
               J("T4", (0.0, 260.0), "stop"), J("T5", (520.0, 260.0), "stop")),
    roads=(R("T1.E", "T2.W", 2, 11.2, crosswalk=0.6), R("T2.E", "T3.W", 2, 13.4, crosswalk=0.5),
           R("T1.N", "T4.S", 1, 11.2, bend=15.0, crosswalk=0.5), R("T3.N", "T5.S", 1, 11.2, bend=-15.0),
           R("T4.E", "T5.W", 1, 11.2, bend=30.0, crosswalk=0.5),
           R("T1.W", None, 1, 13.4), R("T2.S", None, 2, 13.4), R("T3.E", None, 2, 13.4, crosswalk=0.5),
           R("T4.W", None, 1, 11.2),
           R("T5.N", None, 1, 11.2, crosswalk=0.5)),
    carpark_road=0, rotation=0.8)

CORRIDOR = TownLayout(
    name="corridor",
    description="a three-lane signalised corridor with varied limits, two-lane cross streets and a bending back road",
    junctions=(J("J1", (0.0, 0.0)), J("J2", (300.0, 0.0)), J("J3", (600.0, 0.0)),
               J("J4", (0.0, 280.0)), J("J6", (600.0, 280.0))),
    roads=(R("J1.E", "J2.W", 3, 15.6, crosswalk=0.6), R("J2.E", "J3.W", 3, 17.9, crosswalk=0.5),
           R("J1.N", "J4.S", 2, 13.4, crosswalk=0.5), R("J3.N", "J6.S", 2, 13.4, crosswalk=0.4),
           R("J4.E", "J6.W", 2, 11.2, bend=25.0, crosswalk=0.5),
           R("J1.W", None, 3, 15.6, crosswalk=0.5), R("J1.S", None, 2, 13.4), R("J2.S", None, 2, 11.2, crosswalk=0.5),
           R("J3.E", None, 3, 17.9), R("J3.S", None, 2, 13.4), R("J4.W", None, 2, 13.4), R("J6.E", None, 2, 13.4)),
    carpark_road=0, rotation=1.3)

MIXED = TownLayout(
    name="mixed",
    description="held out: a three-lane road ending at a signalised junction, an all-way stop, a merge and a "
                "quarter-circle road",
    junctions=(J("H1", (0.0, 0.0)), J("H2", (300.0, 0.0), "stop"), J("H3", (300.0, 300.0), "merge")),
    roads=(R("H1.E", "H2.W", 2, 13.4, crosswalk=0.5), R("H1.N", "H3.W", 2, 13.4),
           R("H2.N", "H3.S", 1, 11.2, bend=20.0), R("H1.W", None, 3, 15.6), R("H1.S", None, 1, 11.2),
           R("H2.E", None, 1, 13.4, crosswalk=0.5), R("H2.S", None, 1, 11.2), R("H3.E", None, 2, 13.4)),
    carpark_road=0, rotation=2.4)

# Map location -> town. The four nuPlan locations hold the seen towns.
SEEN_TOWNS: Dict[str, TownLayout] = {
    "sg-one-north": GRID_DOWNTOWN,
    "us-ma-boston": ARTERIAL,
    "us-pa-pittsburgh-hazelwood": SUBURBAN,
    "us-nv-las-vegas-strip": CORRIDOR,
}
HELD_OUT_LOCATION = "xx-synthetic-heldout"
HELD_OUT_TOWNS: Dict[str, TownLayout] = {HELD_OUT_LOCATION: MIXED}
TOWNS: Dict[str, TownLayout] = {**SEEN_TOWNS, **HELD_OUT_TOWNS}
