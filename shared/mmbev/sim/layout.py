"""The static world: road geometry, the ground's appearance (camera colour and LiDAR reflectivity) as a function
of global (x, y), and the static clutter (buildings, walls, poles, trees) as boxes.

The ground is the plane z = 0 in the global frame; roads are straight strips. Everything that is not ground is an
oriented box ("solid"), so the LiDAR ray caster and the camera rasteriser need only one primitive.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmbev.sim.scenario import Road, Scenario

# Appearance kinds of solids (the camera's texture and the LiDAR's reflectivity follow the kind).
KIND_OF_CLASS = {
    "car": 0, "truck": 1, "construction_vehicle": 2, "bus": 3, "trailer": 4, "barrier": 5, "motorcycle": 6,
    "bicycle": 7, "pedestrian": 8, "traffic_cone": 9,
}
KIND_BUILDING, KIND_WALL, KIND_POLE, KIND_TRUNK, KIND_CANOPY = 10, 11, 12, 13, 14

GROUND_BGR = {"grass": (0.22, 0.42, 0.30), "pavement": (0.50, 0.50, 0.50), "dirt": (0.32, 0.43, 0.52)}
ASPHALT_BGR = np.array([0.33, 0.32, 0.31], np.float32)
SIDEWALK_BGR = np.array([0.62, 0.62, 0.60], np.float32)
WHITE_BGR = np.array([0.88, 0.88, 0.86], np.float32)
YELLOW_BGR = np.array([0.15, 0.70, 0.85], np.float32)
LINE_HALF_WIDTH = 0.075  # painted lines are 15 cm wide


@dataclass
class Solids:
    """A set of oriented boxes in the global frame with their appearance; row i of every array is solid i."""
    center: np.ndarray  # (N, 3)
    size_wlh: np.ndarray  # (N, 3)
    yaw: np.ndarray  # (N,)
    kind: np.ndarray  # (N,) int, KIND_*
    color: np.ndarray  # (N, 3) float32 BGR 0..1, main colour
    color2: np.ndarray  # (N, 3) float32 BGR 0..1, secondary colour (glass, trousers, stripes)
    reflectivity: np.ndarray  # (N,) float32, LiDAR reflectivity 0..1

    def __len__(self):
        return len(self.yaw)

    @staticmethod
    def concat(parts: list["Solids"]) -> "Solids":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Solids.empty()
        return Solids(*(np.concatenate([getattr(p, f) for p in parts]) for f in Solids.__dataclass_fields__))

    @staticmethod
    def empty() -> "Solids":
        z3 = np.zeros((0, 3), np.float64)
        return Solids(z3, z3.copy(), np.zeros(0), np.zeros(0, int), np.zeros((0, 3), np.float32),
                      np.zeros((0, 3), np.float32), np.zeros(0, np.float32))


def road_frame(road: Road):
    """(origin xy, unit heading, unit left) of a road's centre line."""
    h = np.radians(road.heading_deg)
    return np.array(road.start, float), np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])


def road_extent(road: Road) -> tuple[float, float]:
    """Lateral extent of the paved carriageway (right edge as a negative offset, left edge)."""
    right = road.lanes_forward * road.lane_width_m + road.parking_strip_m
    left = road.lanes_backward * road.lane_width_m + road.parking_strip_m
    return -right, left


def lane_offset(road: Road, lane: int, forward: bool) -> float:
    """Lateral offset of a lane centre (lane 0 is next to the centre line; forward lanes are on the right)."""
    return -(lane + 0.5) * road.lane_width_m if forward else (lane + 0.5) * road.lane_width_m


def road_point(road: Road, s: float, lateral: float) -> np.ndarray:
    o, f, left = road_frame(road)
    return o + s * f + lateral * left


def _hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic per-cell pseudo-random value in [0, 1) (integer hash, no state)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(np.float32) / 65536.0


class Ground:
    """The ground's camera colour (BGR 0..1) and LiDAR reflectivity at global (x, y)."""

    def __init__(self, scenario: Scenario, salt: int):
        self.roads = scenario.roads
        self.lots = scenario.parking_lots
        self.base = np.array(GROUND_BGR[scenario.environment.ground], np.float32)
        self.base_reflectivity = {"grass": 0.25, "pavement": 0.12, "dirt": 0.18}[scenario.environment.ground]
        self.salt = salt
        # The same geometry as flat arrays for the compiled appearance (kernels.ground_appearance).
        n_cross = max([len(r.crosswalks_at_m) for r in self.roads] + [0])
        self._roads = np.zeros((len(self.roads), 11))
        self._road_meta = np.full((len(self.roads), 2 + n_cross), np.nan)
        for i, road in enumerate(self.roads):
            o, f, left = road_frame(road)
            lo, hi = road_extent(road)
            self._roads[i] = [o[0], o[1], f[0], f[1], left[0], left[1], road.length_m, lo, hi, road.sidewalk_m,
                              road.lane_width_m]
            self._road_meta[i, :2] = road.lanes_forward, road.lanes_backward
            self._road_meta[i, 2:2 + len(road.crosswalks_at_m)] = road.crosswalks_at_m
        self._lots = np.array([[lot.center[0], lot.center[1], np.cos(np.radians(lot.heading_deg)),
                                np.sin(np.radians(lot.heading_deg)), lot.size_m[0] / 2, lot.size_m[1] / 2,
                                lot.aisle_m, lot.bay_length_m, lot.bay_width_m] for lot in self.lots],
                              float).reshape(-1, 9)

    def _local(self, road: Road, x, y):
        o, f, left = road_frame(road)
        dx, dy = x - o[0], y - o[1]
        return dx * f[0] + dy * f[1], dx * left[0] + dy * left[1]

    def on_carriageway(self, x, y) -> np.ndarray:
        inside = np.zeros(np.shape(x), bool)
        for road in self.roads:
            s, l = self._local(road, x, y)
            lo, hi = road_extent(road)
            inside |= (s >= 0) & (s <= road.length_m) & (l >= lo) & (l <= hi)
        for lot in self.lots:
            inside |= self._in_lot(lot, x, y)[0]
        return inside

    def _in_lot(self, lot, x, y):
        h = np.radians(lot.heading_deg)
        dx, dy = x - lot.center[0], y - lot.center[1]
        a = dx * np.cos(h) + dy * np.sin(h)
        b = -dx * np.sin(h) + dy * np.cos(h)
        return (np.abs(a) <= lot.size_m[0] / 2) & (np.abs(b) <= lot.size_m[1] / 2), a, b

    def appearance(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(colour (N, 3) float32, reflectivity (N,) float32) for flat arrays of global x, y (compiled:
        kernels.ground_appearance, the reference below point by point)."""
        from mmbev.sim import kernels
        return kernels.ground_appearance(np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32),
                                         self.salt, self.base, np.float32(self.base_reflectivity), self._roads,
                                         self._road_meta, self._lots, ASPHALT_BGR, SIDEWALK_BGR, WHITE_BGR,
                                         YELLOW_BGR, LINE_HALF_WIDTH)

    def appearance_reference(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """appearance() in numpy, road by road: the readable definition the compiled kernel follows."""
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        n = x.shape[0]
        grain = _hash01(np.floor(x * 3.0), np.floor(y * 3.0), self.salt)  # 33 cm grain
        patch = _hash01(np.floor(x * 0.25), np.floor(y * 0.25), self.salt + 1)  # 4 m patches
        color = np.empty((n, 3), np.float32)
        color[:] = self.base
        refl = np.full(n, self.base_reflectivity, np.float32)
        paved = np.zeros(n, bool)
        marks = np.zeros(n, np.int8)  # 0 none, 1 white, 2 yellow
        locals_ = [self._local(r, x, y) for r in self.roads]
        in_road = []
        for road, (s, l) in zip(self.roads, locals_):
            lo, hi = road_extent(road)
            along = (s >= 0) & (s <= road.length_m)
            walk = along & (l >= lo - road.sidewalk_m) & (l <= hi + road.sidewalk_m) & ((l < lo) | (l > hi))
            color[walk] = SIDEWALK_BGR
            refl[walk] = 0.2
            inside = along & (l >= lo) & (l <= hi)
            in_road.append(inside)
            paved |= inside
        for lot in self.lots:
            inside, a, b = self._in_lot(lot, x, y)
            paved |= inside
            # Bay lines: across the lot every bay width, in the two rows beside the aisle.
            row = (np.abs(b) > lot.aisle_m / 2) & (np.abs(b) < lot.aisle_m / 2 + lot.bay_length_m)
            across = np.abs(((a + lot.size_m[0] / 2) % lot.bay_width_m)) < 2 * LINE_HALF_WIDTH
            end = np.abs(np.abs(b) - (lot.aisle_m / 2 + lot.bay_length_m)) < LINE_HALF_WIDTH
            marks[inside & ((row & across) | end)] = 1
        color[paved] = ASPHALT_BGR
        refl[paved] = 0.07
        for k, (road, (s, l)) in enumerate(zip(self.roads, locals_)):
            # Markings stop where another road's carriageway crosses this one (the junction box).
            other = np.zeros(n, bool)
            for j, inside in enumerate(in_road):
                if j != k:
                    other |= inside
            here = in_road[k] & ~other
            w = road.lane_width_m
            lo, hi = road_extent(road)
            dashed = (s % 9.0) < 3.0
            if road.lanes_forward and road.lanes_backward:
                marks[here & (np.abs(np.abs(l) - 0.12) < 0.06)] = 2
            for j in range(1, road.lanes_forward):
                marks[here & dashed & (np.abs(l + j * w) < LINE_HALF_WIDTH)] = 1
            for j in range(1, road.lanes_backward):
                marks[here & dashed & (np.abs(l - j * w) < LINE_HALF_WIDTH)] = 1
            edge_r, edge_l = -road.lanes_forward * w, road.lanes_backward * w
            marks[here & ((np.abs(l - edge_r) < LINE_HALF_WIDTH) | (np.abs(l - edge_l) < LINE_HALF_WIDTH))] = 1
            for sc in road.crosswalks_at_m:
                zebra = in_road[k] & (np.abs(s - sc) < 2.0)
                marks[zebra] = 0
                marks[zebra & (((l - lo) % 1.2) < 0.6)] = 1
        color[marks == 1] = WHITE_BGR
        color[marks == 2] = YELLOW_BGR
        refl[marks > 0] = 0.55  # retro-reflective paint
        shade = (0.88 + 0.16 * grain + 0.08 * (patch - 0.5))[:, None]
        return color * shade, refl * (0.8 + 0.4 * grain)


def carriageway_polygons(scenario: Scenario, margin: float = 0.0) -> list[np.ndarray]:
    """Footprints (4, 2) of every road's carriageway plus sidewalks (for keeping clutter off the road)."""
    out = []
    for road in scenario.roads:
        lo, hi = road_extent(road)
        lo -= road.sidewalk_m + margin
        hi += road.sidewalk_m + margin
        out.append(np.array([road_point(road, s, l) for s, l in
                             ((-margin, lo), (road.length_m + margin, lo), (road.length_m + margin, hi),
                              (-margin, hi))]))
    for lot in scenario.parking_lots:
        h = np.radians(lot.heading_deg)
        f, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
        a, b = lot.size_m[0] / 2 + margin, lot.size_m[1] / 2 + margin
        c = np.array(lot.center)
        out.append(np.array([c + sa * a * f + sb * b * left for sa, sb in ((1, 1), (1, -1), (-1, -1), (-1, 1))]))
    return out
