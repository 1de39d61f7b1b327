"""Turning a scenario recipe and a seed into a concrete scene: the ego and actor specs and the static clutter.

Every placement is checked against everything placed before it (bird's-eye footprints with a safety margin), so a
scene never starts with overlapping objects; an actor that finds no free spot in a bounded number of tries is left
out rather than squeezed in.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from shapely.geometry import Polygon

from mmbev.core.classes import MEAN_SIZE_WLH, MOTORIZED
from mmbev.sim.layout import (KIND_BUILDING, KIND_CANOPY, KIND_OF_CLASS, KIND_POLE, KIND_TRUNK, KIND_WALL, Solids,
                     carriageway_polygons, lane_offset, road_extent, road_frame, road_point)
from mmbev.sim.motion import AgentSpec, ResolvedManeuver
from mmbev.sim.scenario import ActorGroup, Maneuver, Scenario

EGO_SIZE_WLH = np.array([1.73, 4.08, 1.56])  # Renault Zoe, the nuScenes data-collection car
EGO_REAR_AXLE_TO_CENTER_M = 1.3
PLACEMENT_TRIES = 40
FOOTPRINT_MARGIN_M = 0.3

# Per-class colour palettes (BGR 0..1): main colour, secondary colour (glass / trousers / stripes).
PALETTE = {
    "car": ([(0.92, 0.92, 0.92), (0.72, 0.72, 0.74), (0.08, 0.08, 0.09), (0.12, 0.12, 0.70), (0.60, 0.30, 0.10),
             (0.40, 0.40, 0.42), (0.20, 0.35, 0.15), (0.55, 0.65, 0.80)], [(0.22, 0.18, 0.16)]),
    "truck": ([(0.90, 0.90, 0.90), (0.65, 0.35, 0.10), (0.15, 0.15, 0.65), (0.55, 0.55, 0.55)], [(0.22, 0.18, 0.16)]),
    "construction_vehicle": ([(0.05, 0.72, 0.95), (0.05, 0.45, 0.95), (0.10, 0.60, 0.80)], [(0.10, 0.10, 0.10)]),
    "bus": ([(0.88, 0.88, 0.86), (0.15, 0.15, 0.70), (0.60, 0.35, 0.15), (0.20, 0.55, 0.20)], [(0.25, 0.20, 0.15)]),
    "trailer": ([(0.85, 0.85, 0.85), (0.60, 0.60, 0.62), (0.20, 0.30, 0.55), (0.45, 0.25, 0.10)], [(0.20, 0.20, 0.20)]),
    "barrier": ([(0.70, 0.70, 0.68), (0.15, 0.15, 0.80)], [(0.95, 0.95, 0.95)]),
    "motorcycle": ([(0.08, 0.08, 0.08), (0.10, 0.10, 0.65), (0.55, 0.30, 0.10)],
                   [(0.15, 0.15, 0.15), (0.10, 0.30, 0.60), (0.70, 0.70, 0.70)]),
    "bicycle": ([(0.15, 0.15, 0.15), (0.10, 0.10, 0.60), (0.50, 0.50, 0.50)],
                [(0.20, 0.60, 0.90), (0.80, 0.30, 0.20), (0.20, 0.70, 0.30), (0.85, 0.85, 0.85)]),
    "pedestrian": ([(0.20, 0.20, 0.75), (0.80, 0.50, 0.20), (0.85, 0.85, 0.85), (0.15, 0.15, 0.15), (0.30, 0.70, 0.30),
                    (0.30, 0.80, 0.90), (0.60, 0.20, 0.60)], [(0.35, 0.20, 0.10), (0.12, 0.12, 0.12), (0.45, 0.60, 0.70)]),
    "traffic_cone": ([(0.05, 0.40, 0.95)], [(0.95, 0.95, 0.95)]),
}
REFLECTIVITY = {"car": 0.45, "truck": 0.45, "construction_vehicle": 0.5, "bus": 0.45, "trailer": 0.5,
                "barrier": 0.4, "motorcycle": 0.35, "bicycle": 0.3, "pedestrian": 0.25, "traffic_cone": 0.6}
FACADES = [(0.62, 0.74, 0.82), (0.30, 0.35, 0.60), (0.70, 0.70, 0.70), (0.85, 0.85, 0.82), (0.45, 0.50, 0.55),
           (0.50, 0.62, 0.75)]


def draw(rng: np.random.Generator, value) -> float:
    """A number, or a uniform sample of a [low, high] range."""
    if isinstance(value, (tuple, list)):
        return float(rng.uniform(value[0], value[1]))
    return float(value)


def footprint(x, y, yaw, w, length, margin=0.0) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2 + margin, w / 2 + margin
    pts = [(x + c * a - s * b, y + s * a + c * b) for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]
    return Polygon(pts)


def sample_size(rng, class_name: str) -> np.ndarray:
    mean = np.array(MEAN_SIZE_WLH[class_name])
    if class_name == "pedestrian":
        h = rng.uniform(1.50, 1.95)
        return np.array([rng.uniform(0.55, 0.80), rng.uniform(0.55, 0.85), h])
    return mean * np.clip(rng.normal(1.0, 0.06, 3), 0.85, 1.15)


def _draw_set(rng, value) -> float:
    """draw() of a field that defaults to 0: no random draw when it is unset, so adding such a field to the schema
    leaves every existing scenario's seeds the scenes they were."""
    return 0.0 if value == 0.0 else draw(rng, value)


def resolve_maneuvers(rng, maneuvers: tuple[Maneuver, ...], lane_width: float) -> list[ResolvedManeuver]:
    return [ResolvedManeuver(kind=m.kind, start_s=draw(rng, m.at_s) if m.after_m is None and m.ego_within_m is None else float("inf"), accel_mps2=draw(rng, m.accel_mps2),
                             until_speed_mps=draw(rng, m.until_speed_mps), duration_s=max(draw(rng, m.duration_s), 0.2),
                             angle_rad=np.radians(draw(rng, m.angle_deg)), lateral_m=m.lanes * lane_width,
                             after_m=draw(rng, m.after_m) if m.after_m is not None else -1.0,
                             ego_within_m=draw(rng, m.ego_within_m) if m.ego_within_m is not None else -1.0,
                             arc_m=draw(rng, m.arc_m) if m.arc_m is not None else float("nan"))
            for m in maneuvers]


@dataclass
class Scene:
    agents: list  # AgentSpec; agents[0] is the ego
    appearance: Solids  # per actor (agents[1:]) colours/kinds; geometry columns are placeholders
    clutter: Solids
    ego_start_s: float


class _Occupancy:
    def __init__(self):
        self.polys: list[Polygon] = []

    def free(self, poly: Polygon) -> bool:
        return not any(poly.intersects(p) for p in self.polys)

    def add(self, poly: Polygon):
        self.polys.append(poly)


def build_clutter(scenario: Scenario, rng, occupancy: _Occupancy) -> Solids:
    roads_keepout = [Polygon(p) for p in carriageway_polygons(scenario, margin=0.3)]
    rows = []  # (cx, cy, cz, w, l, h, yaw, kind, color, color2, refl)

    def add(cx, cy, cz, w, l, h, yaw, kind, color, color2, refl, check=True):
        poly = footprint(cx, cy, yaw, w, l)
        if check and (any(poly.intersects(k) for k in roads_keepout) or not occupancy.free(poly)):
            return False
        occupancy.add(poly)
        rows.append((cx, cy, cz, w, l, h, yaw, kind, color, color2, refl))
        return True

    cl = scenario.clutter
    for ri in cl.roads:
        road = scenario.roads[ri]
        o, f, left = road_frame(road)
        heading = np.radians(road.heading_deg)
        lo, hi = road_extent(road)
        sides = {"right": (-1,), "left": (1,), "both": (-1, 1)}
        edge = {-1: lo - road.sidewalk_m, 1: hi + road.sidewalk_m}
        if cl.buildings is not None:
            b = cl.buildings
            for side in sides[b.sides]:
                s = -20.0
                while s < road.length_m + 20:
                    length = draw(rng, b.length_m)
                    depth = draw(rng, b.depth_m)
                    lat = edge[side] + side * (draw(rng, b.setback_m) + depth / 2)
                    p = o + (s + length / 2) * f + lat * left
                    h = draw(rng, b.height_m)
                    facade = np.array(FACADES[rng.integers(len(FACADES))]) * rng.uniform(0.85, 1.1)
                    add(p[0], p[1], h / 2, depth, length, h, heading, KIND_BUILDING, facade,
                        np.array([0.35, 0.28, 0.22]) * rng.uniform(0.8, 1.2), 0.25)
                    s += length + draw(rng, b.gap_m)
        if cl.walls:
            for side in (-1, 1):
                for s in np.arange(0.0, road.length_m, 10.0):
                    p = o + (s + 5.0) * f + (edge[side] + side * 0.3) * left
                    add(p[0], p[1], 0.5, 0.4, 9.9, 1.0, heading, KIND_WALL, np.array([0.62, 0.63, 0.62]),
                        np.array([0.5, 0.5, 0.5]), 0.3, check=False)
                    p = o + (s + 5.0) * f + (edge[side] + side * 8.0) * left
                    add(p[0], p[1], 2.0, 0.3, 9.95, 4.0, heading, KIND_WALL, np.array([0.45, 0.52, 0.50]),
                        np.array([0.4, 0.4, 0.4]), 0.3, check=False)
        for spacing, kind in ((cl.pole_spacing_m, KIND_POLE), (cl.tree_spacing_m, KIND_TRUNK)):
            if spacing is None or road.sidewalk_m < 1.0:
                continue
            for side in (-1, 1):
                s = rng.uniform(0, draw(rng, spacing))
                while s < road.length_m:
                    if kind == KIND_POLE:
                        p = o + s * f + (edge[side] - side * 0.35) * left
                        h = rng.uniform(5.0, 8.0)
                        add(p[0], p[1], h / 2, 0.22, 0.22, h, heading, KIND_POLE, np.array([0.45, 0.45, 0.47]),
                            np.array([0.3, 0.3, 0.3]), 0.45, check=False)
                    else:
                        p = o + s * f + (edge[side] + side * rng.uniform(1.2, 3.0)) * left
                        trunk_h = rng.uniform(2.0, 3.0)
                        if add(p[0], p[1], trunk_h / 2, 0.3, 0.3, trunk_h, heading + rng.uniform(0, 1.5), KIND_TRUNK,
                               np.array([0.16, 0.25, 0.33]), np.array([0.1, 0.15, 0.2]), 0.25):
                            cw, ch = rng.uniform(2.0, 4.0), rng.uniform(2.0, 4.0)
                            green = np.array([0.15, 0.42, 0.22]) * rng.uniform(0.7, 1.2)
                            rows.append((p[0], p[1], trunk_h + ch / 2, cw, cw, ch, heading + rng.uniform(0, 1.5),
                                         KIND_CANOPY, green, green * 0.6, 0.18))
                    s += draw(rng, spacing)
    return _solids(rows)


def _solids(rows) -> Solids:
    """Rows (cx, cy, cz, w, l, h, yaw, kind, color, color2, refl) as Solids."""
    if not rows:
        return Solids.empty()
    arr = list(zip(*rows))
    return Solids(center=np.array([arr[0], arr[1], arr[2]], float).T, size_wlh=np.array([arr[3], arr[4], arr[5]]).T,
                  yaw=np.array(arr[6], float), kind=np.array(arr[7], int),
                  color=np.array(arr[8], np.float32), color2=np.array(arr[9], np.float32),
                  reflectivity=np.array(arr[10], np.float32))


# Street furniture: (name, weight, (w, l, h) ranges, kind, reflectivity). Sizes overlap the small classes'
# (a bin is pedestrian-sized, a bollard cone-sized, a fence run barrier-shaped) on purpose: the detector must tell
# them apart by shape, context and appearance, as on a real street.
FURNITURE = (
    ("bin", 3, ((0.5, 0.7), (0.5, 0.7), (0.9, 1.2)), KIND_WALL, 0.3),
    ("bollard", 3, ((0.15, 0.25), (0.15, 0.25), (0.7, 1.1)), KIND_POLE, 0.5),
    ("hydrant", 1, ((0.25, 0.35), (0.25, 0.35), (0.6, 0.8)), KIND_POLE, 0.4),
    ("sign", 2, ((0.08, 0.12), (0.08, 0.12), (2.2, 3.0)), KIND_POLE, 0.6),
    ("bench", 1, ((0.45, 0.6), (1.4, 2.0), (0.75, 0.9)), KIND_WALL, 0.25),
    ("bush", 3, ((0.6, 1.5), (0.8, 2.5), (0.5, 1.3)), KIND_CANOPY, 0.2),
    ("fence", 2, ((0.05, 0.1), (2.0, 6.0), (0.9, 1.3)), KIND_WALL, 0.35),
    ("box", 1, ((0.4, 1.0), (0.4, 1.2), (0.4, 1.2)), KIND_WALL, 0.3),
)
_FURNITURE_P = np.array([w for _, w, *_ in FURNITURE], float) / sum(w for _, w, *_ in FURNITURE)


def _add_furniture(add, rows, rng, p, heading: float) -> None:
    """One random piece of street furniture at ground point p (a sign gets its plate on top)."""
    name, _, (wr, lr, hr), kind, refl = FURNITURE[rng.choice(len(FURNITURE), p=_FURNITURE_P)]
    w, length, h = rng.uniform(*wr), rng.uniform(*lr), rng.uniform(*hr)
    yaw = heading + (rng.uniform(-0.3, 0.3) if name in ("bench", "fence") else rng.uniform(0, np.pi))
    grey = rng.uniform(0.15, 0.75)
    color = np.clip(np.array([grey, grey, grey]) * rng.uniform(0.8, 1.2, 3), 0, 1)
    if kind == KIND_CANOPY:
        color = np.array([0.15, 0.42, 0.22]) * rng.uniform(0.6, 1.2)
    refl = float(refl * rng.uniform(0.6, 1.5))
    if add(p[0], p[1], h / 2, w, length, h, yaw, kind, color, color * 0.6, min(refl, 1.0)) and name == "sign":
        pw = rng.uniform(0.5, 0.9)
        rows.append((p[0], p[1], h + pw / 2, 0.05, pw, pw, heading + np.pi / 2, KIND_WALL,
                     np.array([0.9, 0.9, 0.9]), np.array([0.2, 0.2, 0.7]), 0.95))  # retro-reflective plate


def _appearance(rng, class_name: str):
    mains, seconds = PALETTE[class_name]
    jitter = rng.uniform(0.9, 1.1, 3)
    main = np.clip(np.array(mains[rng.integers(len(mains))]) * jitter, 0, 1)
    second = np.clip(np.array(seconds[rng.integers(len(seconds))]) * rng.uniform(0.9, 1.1, 3), 0, 1)
    refl = REFLECTIVITY[class_name] * rng.uniform(0.8, 1.2) * (0.7 + 0.5 * float(main.mean()))
    return main, second, min(refl, 1.0)


def build_scene(scenario: Scenario, rng: np.random.Generator) -> Scene:
    occupancy = _Occupancy()
    clutter = build_clutter(scenario, rng, occupancy)
    static_polys: list[Polygon] = list(occupancy.polys)

    ego_road = scenario.roads[scenario.ego.road]
    ego_s = draw(rng, scenario.ego.start_s_m)
    ego_lat = lane_offset(ego_road, scenario.ego.lane, True)
    heading = np.radians(ego_road.heading_deg)
    centre = road_point(ego_road, ego_s, ego_lat)
    rear = centre - EGO_REAR_AXLE_TO_CENTER_M * np.array([np.cos(heading), np.sin(heading)])
    ego_speed = draw(rng, scenario.ego.speed_mps)
    ego_desired = draw(rng, scenario.ego.desired_speed_mps) if scenario.ego.desired_speed_mps is not None else ego_speed
    ego = AgentSpec("car", EGO_SIZE_WLH.copy(), rear[0], rear[1], heading, ego_speed, "idm",
                    desired_speed=ego_desired, max_accel=2.0,
                    maneuvers=resolve_maneuvers(rng, scenario.ego.maneuvers, ego_road.lane_width_m),
                    ref_offset_m=EGO_REAR_AXLE_TO_CENTER_M, reactive=scenario.ego.reactive,
                    reaction_s=_draw_set(rng, scenario.ego.reaction_s))
    occupancy.add(footprint(centre[0], centre[1], heading, EGO_SIZE_WLH[0], EGO_SIZE_WLH[1], 0.5))
    agents = [ego]
    looks = []
    for gi, group in enumerate(scenario.actors):
        count = group.count if isinstance(group.count, int) else int(rng.integers(group.count[0], group.count[1] + 1))
        road = scenario.roads[group.road]
        line_start = ego_s + rng.uniform(*group.s_range_m) if group.placement == "roadside" else None
        for k in range(count):
            size = sample_size(rng, group.class_name)
            for _ in range(PLACEMENT_TRIES):
                cand = _place(rng, scenario, group, road, size, ego_s, k, line_start)
                if cand is None:
                    continue
                spec, sweep_poly = cand
                poly = footprint(spec.x, spec.y, spec.yaw, size[0], size[1], FOOTPRINT_MARGIN_M)
                if not occupancy.free(poly):
                    continue
                if sweep_poly is not None and any(sweep_poly.intersects(p) for p in static_polys):
                    continue
                occupancy.add(poly)
                if spec.controller == "static":
                    static_polys.append(poly)
                agents.append(spec)
                looks.append(_appearance(rng, group.class_name) + (KIND_OF_CLASS[group.class_name],))
                break
    n = len(looks)
    appearance = Solids(center=np.zeros((n, 3)), size_wlh=np.zeros((n, 3)), yaw=np.zeros(n),
                        kind=np.array([lk[3] for lk in looks], int),
                        color=np.array([lk[0] for lk in looks], np.float32).reshape(n, 3),
                        color2=np.array([lk[1] for lk in looks], np.float32).reshape(n, 3),
                        reflectivity=np.array([lk[2] for lk in looks], np.float32))
    furniture = build_furniture(scenario, rng.spawn(1)[0], occupancy)
    if furniture is not None:
        clutter = Solids.concat([clutter, furniture])
    return Scene(agents=agents, appearance=appearance, clutter=clutter, ego_start_s=ego_s)


def build_furniture(scenario: Scenario, rng, occupancy: _Occupancy) -> Optional[Solids]:
    """Street furniture (FURNITURE) along the sidewalks' outer strip, where nothing stands at the start (the
    actors placed first). Placed last, from its own random stream (`rng`), so it leaves the rest of a seed's scene
    as it was; not added to the occupancy."""
    cl = scenario.clutter
    if cl.furniture_spacing_m is None:
        return None
    rows = []

    def add(cx, cy, cz, w, l, h, yaw, kind, color, color2, refl):
        if not occupancy.free(footprint(cx, cy, yaw, w, l)):
            return False
        rows.append((cx, cy, cz, w, l, h, yaw, kind, color, color2, refl))
        return True

    for ri in cl.roads:
        road = scenario.roads[ri]
        if road.sidewalk_m < 1.0:
            continue
        o, f, left = road_frame(road)
        heading = np.radians(road.heading_deg)
        lo, hi = road_extent(road)
        edge = {-1: lo - road.sidewalk_m, 1: hi + road.sidewalk_m}
        for side in (-1, 1):
            s = rng.uniform(0, draw(rng, cl.furniture_spacing_m))
            while s < road.length_m:
                _add_furniture(add, rows, rng, o + s * f + (edge[side] - side * rng.uniform(0.2, 0.8)) * left,
                               heading)
                s += draw(rng, cl.furniture_spacing_m)
    return _solids(rows)


def _place(rng, scenario: Scenario, group: ActorGroup, road, size, ego_s, k, line_start):
    """One candidate (AgentSpec, swept path polygon or None) for actor k of a group, or None."""
    cls = group.class_name
    w, length = size[0], size[1]
    heading = np.radians(road.heading_deg)
    lo, hi = road_extent(road)
    maneuvers = resolve_maneuvers(rng, group.maneuvers, road.lane_width_m)
    speed = draw(rng, group.speed_mps)
    vehicle = cls in MOTORIZED or cls in ("bicycle", "motorcycle")
    side = group.side if group.side != "both" else ("right" if rng.random() < 0.5 else "left")
    # s ranges are relative to the ego's start on the ego's road, absolute (from the road's start) elsewhere.
    if group.road != scenario.ego.road:
        ego_s = 0.0
    if group.placement in ("lane", "ahead"):
        if group.placement == "ahead":
            lane = scenario.ego.lane - group.lane_offset
            if not 0 <= lane < road.lanes_forward:
                raise ValueError(f"actor {cls}: lane_offset {group.lane_offset} leaves the ego's road")
            forward = True
            s = ego_s + EGO_SIZE_WLH[1] / 2 + draw(rng, group.gap_m) + length / 2
        else:
            forward = {"forward": True, "backward": False}.get(group.direction, bool(rng.random() < 0.5))
            n_lanes = road.lanes_forward if forward else road.lanes_backward
            if n_lanes == 0:
                forward = not forward
                n_lanes = road.lanes_forward if forward else road.lanes_backward
            lane = group.lane if group.lane is not None else int(rng.integers(n_lanes))
            lane = min(lane, n_lanes - 1)
            s = ego_s + rng.uniform(*group.s_range_m)
        shift = _draw_set(rng, group.lateral_m)  # + to the driver's left
        lat = lane_offset(road, lane, forward) + rng.normal(0, 0.15) + (shift if forward else -shift)
        yaw = heading if forward else heading + np.pi
        p = road_point(road, s, lat)
        return AgentSpec(cls, size, p[0], p[1], yaw, speed, "idm" if vehicle else "free", desired_speed=speed,
                         max_accel=1.5, maneuvers=maneuvers, reactive=group.reactive,
                         reaction_s=_draw_set(rng, group.reaction_s)), None
    if group.placement == "parked":
        s = ego_s + rng.uniform(*group.s_range_m)
        if any(abs(s - c) < 5.0 for c in road.crosswalks_at_m):
            return None
        strip = road.parking_strip_m
        if side == "right":
            lat = lo + (strip / 2 if strip >= w else w / 2 + 0.25)
            yaw = heading
        else:
            lat = hi - (strip / 2 if strip >= w else w / 2 + 0.25)
            yaw = heading + np.pi
        p = road_point(road, s, lat + rng.normal(0, 0.1))
        return AgentSpec(cls, size, p[0], p[1], yaw + rng.normal(0, 0.03), 0.0, "static"), None
    if group.placement == "sidewalk":
        if road.sidewalk_m < 1.2:
            raise ValueError(f"actor {cls}: sidewalk placement on a road without a sidewalk")
        s = ego_s + rng.uniform(*group.s_range_m)
        off = rng.uniform(0.5, road.sidewalk_m - 0.9)  # clear of the poles at the outer edge
        lat = lo - off if side == "right" else hi + off
        p = road_point(road, s, lat)
        if speed > 0:
            yaw = heading + (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.03)
            return AgentSpec(cls, size, p[0], p[1], yaw, speed, "free", desired_speed=speed), None
        return AgentSpec(cls, size, p[0], p[1], rng.uniform(-np.pi, np.pi), 0.0, "static"), None
    if group.placement == "crossing":
        if road.crosswalks_at_m and not group.mid_block and rng.random() < 0.8:
            s = road.crosswalks_at_m[int(rng.integers(len(road.crosswalks_at_m)))] + rng.uniform(-1.5, 1.5)
        else:
            s = ego_s + rng.uniform(*group.s_range_m)
        kerb_gap = rng.uniform(0.4, 1.2)
        if group.mid_block and road.parking_strip_m > 0:  # between the parked cars, at the strip's lane edge
            kerb_gap = -road.parking_strip_m + rng.uniform(0.4, 0.8)
        if side == "right":
            lat, yaw = lo - kerb_gap, heading + np.pi / 2
        else:
            lat, yaw = hi + kerb_gap, heading - np.pi / 2
        p = road_point(road, s, lat)
        far = road_point(road, s, hi + 0.8 if side == "right" else lo - 0.8)
        dist = float(np.hypot(*(far - p)))
        if group.start_walk_ego_m is not None:
            v0 = 0.0
            mans = maneuvers + [ResolvedManeuver("accel", float("inf"), accel_mps2=1.5, until_speed_mps=speed,
                                                 ego_within_m=draw(rng, group.start_walk_ego_m))]
        elif group.start_walk_s is None:
            v0, mans = speed, maneuvers
        else:
            v0 = 0.0
            mans = maneuvers + [ResolvedManeuver("accel", draw(rng, group.start_walk_s), accel_mps2=1.0,
                                                 until_speed_mps=speed)]
        mid = (p + far) / 2
        path = footprint(mid[0], mid[1], yaw, w, dist)
        return AgentSpec(cls, size, p[0], p[1], yaw, v0, "free", desired_speed=speed, stop_after_m=dist,
                         maneuvers=mans), path
    if group.placement == "roadside":
        s0 = line_start if line_start is not None else ego_s + rng.uniform(*group.s_range_m)
        s = s0 + k * draw(rng, group.spacing_m) + rng.normal(0, 0.1)
        strip = road.parking_strip_m
        if side == "right":
            lat = lo + (strip / 2 if strip > 0 else 0.7)
        else:
            lat = hi - (strip / 2 if strip > 0 else 0.7)
        yaw = heading + (np.pi / 2 if cls == "barrier" else 0.0) + rng.normal(0, 0.05)
        p = road_point(road, s, lat)
        return AgentSpec(cls, size, p[0], p[1], yaw, 0.0, "static"), None
    if group.placement == "lot":
        lot = scenario.parking_lots[group.lot]
        lh = np.radians(lot.heading_deg)
        f, left = np.array([np.cos(lh), np.sin(lh)]), np.array([-np.sin(lh), np.cos(lh)])
        c = np.array(lot.center)
        if cls in MOTORIZED:
            n_bays = int(lot.size_m[0] // lot.bay_width_m)
            bay = int(rng.integers(n_bays))
            row = 1 if rng.random() < 0.5 else -1
            a = -lot.size_m[0] / 2 + (bay + 0.5) * lot.bay_width_m
            b = row * (lot.aisle_m / 2 + lot.bay_length_m / 2)
            p = c + a * f + b * left
            yaw = lh + row * np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0) + rng.normal(0, 0.04)
            return AgentSpec(cls, size, p[0], p[1], yaw, 0.0, "static"), None
        a = rng.uniform(-lot.size_m[0] / 2 + 2, lot.size_m[0] / 2 - 2)
        if speed > 0:  # walking along the aisle
            b = rng.uniform(-lot.aisle_m / 2 + 1, lot.aisle_m / 2 - 1)
        else:  # standing / parked at the heads of the bays, out of the aisle
            row = 1 if rng.random() < 0.5 else -1
            b = row * (lot.aisle_m / 2 + lot.bay_length_m + rng.uniform(0.5, 1.5))
        p = c + a * f + b * left
        if speed > 0:
            yaw = lh + (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.2)
            return AgentSpec(cls, size, p[0], p[1], yaw, speed, "free", desired_speed=speed,
                             stop_after_m=rng.uniform(3, 15)), None
        return AgentSpec(cls, size, p[0], p[1], rng.uniform(-np.pi, np.pi), 0.0, "static"), None
    raise ValueError(f"unknown placement {group.placement!r}")
