"""Kinematics of the ego and the actors: one joint simulation, integrated once per world, then interpolated.

Vehicles (ego included) follow the Intelligent Driver Model (IDM) toward their desired speed and brake for whatever
is in their corridor ahead (other vehicles, cyclists, crossing pedestrians), so any seed gives a scene where nothing
drives through anything in its path -- unless the scenario says otherwise, as logged drives do: a non-reactive agent
(`reactive: false`: a recorded ego that never reacts to what our perception sees, a driver who misjudges) keeps its
scripted speed profile and brakes for nothing; an agent with a reaction time (`reaction_s`) acts on the gap and the
leader's speed as they were that long ago, so it brakes late, and hard (up to MAX_BRAKE_MPS2). Scripted maneuvers add: hard braking (an acceleration cap until a speed), speed
changes (a new desired speed), smooth turns (raised-cosine yaw rate) and lane changes (a smooth heading excursion).
Pedestrians and cyclists on sidewalks/crossings are "free" agents: scripted speed only, and they stop after a set
walking distance (the far kerb). Positions are integrated at 100 Hz; paths are C1-smooth.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

DT_S = 0.01
IDM_S0_M = 2.0  # jam distance
IDM_T_S = 1.2  # desired time headway
IDM_B_MPS2 = 3.0  # comfortable deceleration
MAX_BRAKE_MPS2 = 9.0


@dataclass
class ResolvedManeuver:
    kind: str  # accel | turn | lane_change
    start_s: float
    accel_mps2: float = 0.0
    until_speed_mps: float = 0.0
    duration_s: float = 1.0
    angle_rad: float = 0.0
    lateral_m: float = 0.0
    after_m: float = -1.0  # >= 0: starts when the agent has travelled this far (start_s is then set in flight)
    ego_within_m: float = -1.0  # >= 0: starts when the ego (agent 0) comes this close (BEV centre distance)
    # Set when a turn / lane change starts: the path geometry is laid out over distance, not time, so slowing down
    # mid-turn (for traffic) keeps the same curve.
    start_walk_m: float = float("nan")
    arc_m: float = float("nan")


@dataclass
class AgentSpec:
    class_name: str
    size_wlh: np.ndarray
    x: float
    y: float
    yaw: float
    speed: float
    controller: str  # "idm" | "free" | "static"
    desired_speed: float = 0.0
    max_accel: float = 1.5
    stop_after_m: float = float("inf")  # free agents stop after walking this far
    maneuvers: list = field(default_factory=list)
    ref_offset_m: float = 0.0  # the tracked point sits this far behind the box centre (ego: rear axle)
    reactive: bool = True  # an IDM agent that brakes for what is in its path (False: its scripted profile only)
    reaction_s: float = 0.0  # an IDM agent acts on its leader as it was this long ago


@dataclass
class Tracks:
    """Sampled states (T, N) of every agent at times t_s (T,)."""
    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray

    def at(self, t_s: float) -> dict:
        """Linearly interpolated state of all agents at t_s (clamped to the simulated span): {name: (N,)}."""
        return {k: v[0] for k, v in self.at_many([t_s]).items()}

    def at_many(self, t_s) -> dict:
        """at() for several times at once: {name: (len(t_s), N)}."""
        f = np.clip(np.asarray(t_s, float) / DT_S, 0.0, len(self.t_s) - 1.000001)
        i = f.astype(np.int64)
        a = (f - i)[:, None]
        out = {}
        for name in ("x", "y", "speed", "accel", "yaw_rate"):
            v = getattr(self, name)
            out[name] = v[i] * (1 - a) + v[i + 1] * a
        dyaw = np.arctan2(np.sin(self.yaw[i + 1] - self.yaw[i]), np.cos(self.yaw[i + 1] - self.yaw[i]))
        out["yaw"] = self.yaw[i] + a * dyaw
        return out


def _yaw_rate_of(m: ResolvedManeuver, walked: float, speed: float) -> float:
    """Yaw rate = speed x curvature, with the curvature a smooth function of distance along the maneuver."""
    if m.kind == "accel" or not np.isfinite(m.start_walk_m):
        return 0.0
    sigma = (walked - m.start_walk_m) / m.arc_m
    if not 0.0 <= sigma <= 1.0:
        return 0.0
    if m.kind == "turn":
        return speed * m.angle_rad / m.arc_m * (1.0 - np.cos(2 * np.pi * sigma))
    # lane change: heading excursion psi = A (1 - cos 2 pi sigma) / 2 moves the agent sideways by A L / 2
    amp = np.clip(2.0 * m.lateral_m / m.arc_m, -0.6, 0.6)
    return speed * amp * np.pi / m.arc_m * np.sin(2 * np.pi * sigma)


def simulate(agents: list[AgentSpec], duration_s: float) -> Tracks:
    # Maneuvers carry in-flight state; work on copies so the specs can be simulated again (longer) identically.
    agents = [replace(a, maneuvers=[replace(m) for m in a.maneuvers]) for a in agents]
    n = len(agents)
    steps = int(np.ceil(duration_s / DT_S)) + 2
    x = np.array([a.x for a in agents], float)
    y = np.array([a.y for a in agents], float)
    yaw = np.array([a.yaw for a in agents], float)
    v = np.array([a.speed for a in agents], float)
    v0 = np.array([max(a.desired_speed, 0.1) for a in agents], float)
    amax = np.array([a.max_accel for a in agents], float)
    w = np.array([a.size_wlh[0] for a in agents], float)
    length = np.array([a.size_wlh[1] for a in agents], float)
    ref = np.array([a.ref_offset_m for a in agents], float)
    idm = np.array([a.controller == "idm" for a in agents])
    free = np.array([a.controller == "free" for a in agents])
    stop_after = np.array([a.stop_after_m for a in agents], float)
    walked = np.zeros(n)
    brake_cap = np.full(n, np.inf)  # active scripted braking: accel <= -cap until speed
    brake_until = np.zeros(n)
    free_accel = np.zeros(n)
    free_until = np.zeros(n)
    out = {k: np.zeros((steps, n)) for k in ("x", "y", "yaw", "speed", "accel", "yaw_rate")}
    started = [set() for _ in range(n)]
    scripted = [(i, ag) for i, ag in enumerate(agents) if ag.maneuvers]  # the only ones with events / yaw rate
    idm_rows = np.nonzero(idm)[0]
    reacts = np.array([a.reactive for a in agents], bool)[idm_rows]
    delay = np.array([int(round(max(a.reaction_s, 0.0) / DT_S)) for a in agents], np.int64)[idm_rows]
    delayed = bool(delay.any())
    if delayed:  # what each IDM agent perceived, step by step: the gap to its leader and the leader's speed
        seen_gap = np.full((steps, len(idm_rows)), np.inf)
        seen_v = np.zeros((steps, len(idm_rows)))
    for k in range(steps):
        t = k * DT_S
        # Scripted speed events start.
        for i, ag in scripted:
            for j, m in enumerate(ag.maneuvers):
                if m.after_m >= 0 and walked[i] >= m.after_m:
                    m.start_s = t
                    m.after_m = -1.0
                if m.ego_within_m >= 0 and i > 0 and np.hypot(x[i] - x[0], y[i] - y[0]) <= m.ego_within_m:
                    m.start_s = t
                    m.ego_within_m = -1.0
                if m.kind != "accel" and t >= m.start_s and not np.isfinite(m.start_walk_m):
                    m.start_walk_m = walked[i]
                    if not np.isfinite(m.arc_m):
                        m.arc_m = max(v[i], 1.0) * m.duration_s
                if m.kind == "accel" and j not in started[i] and t >= m.start_s:
                    started[i].add(j)
                    if ag.controller == "idm":
                        if m.accel_mps2 < 0:
                            brake_cap[i], brake_until[i] = -m.accel_mps2, m.until_speed_mps
                        else:
                            v0[i], amax[i] = max(m.until_speed_mps, 0.1), m.accel_mps2
                    elif ag.controller == "free":
                        free_accel[i], free_until[i] = m.accel_mps2, m.until_speed_mps
        cx = x + ref * np.cos(yaw)
        cy = y + ref * np.sin(yaw)
        acc = np.zeros(n)
        if idm.any():
            # Only IDM agents follow a leader: rows are them, columns every agent they may have to brake for.
            ri = idm_rows
            m = len(ri)
            c, s = np.cos(yaw), np.sin(yaw)
            dx = cx[None, :] - cx[ri, None]
            dy = cy[None, :] - cy[ri, None]
            lon = c[ri, None] * dx + s[ri, None] * dy  # (i, j): j in i's frame
            lat = -s[ri, None] * dx + c[ri, None] * dy
            rel = yaw[None, :] - yaw[ri, None]
            cr, sr = np.abs(np.cos(rel)), np.abs(np.sin(rel))
            half_lon_j = cr * length[None, :] / 2 + sr * w[None, :] / 2
            half_lat_j = sr * length[None, :] / 2 + cr * w[None, :] / 2
            gap = lon - length[ri, None] / 2 - half_lon_j
            in_path = (lon > 0) & (np.abs(lat) < w[ri, None] / 2 + half_lat_j + 0.4) & (gap > -1.0)
            in_path[np.arange(m), ri] = False
            gap = np.where(in_path, np.maximum(gap, 0.1), np.inf)
            lead = np.argmin(gap, axis=1)
            s_gap = gap[np.arange(m), lead]
            v_lead = v[lead] * np.cos(rel[np.arange(m), lead])
            if delayed:  # act on the scene as it was reaction_s ago
                seen_gap[k], seen_v[k] = s_gap, v_lead
                past = np.maximum(k - delay, 0)
                s_gap, v_lead = seen_gap[past, np.arange(m)], seen_v[past, np.arange(m)]
            s_gap = np.where(reacts, s_gap, np.inf)  # a non-reactive agent brakes for nothing
            vi = v[ri]
            dv = vi - v_lead
            s_star = IDM_S0_M + np.maximum(0.0, vi * IDM_T_S + vi * dv / (2 * np.sqrt(amax[ri] * IDM_B_MPS2)))
            inter = np.where(np.isfinite(s_gap), (s_star / s_gap) ** 2, 0.0)
            a_idm = np.zeros(n)
            a_idm[ri] = amax[ri] * (1 - (vi / v0[ri]) ** 4 - inter)
            capped = v > brake_until
            a_idm = np.where(np.isfinite(brake_cap) & capped, np.minimum(a_idm, -brake_cap), a_idm)
            done = np.isfinite(brake_cap) & ~capped
            v0 = np.where(done, np.maximum(brake_until, 0.1), v0)
            brake_cap = np.where(done, np.inf, brake_cap)
            acc = np.where(idm, np.clip(a_idm, -MAX_BRAKE_MPS2, amax), acc)
        if free.any():
            towards = np.where(free_accel > 0, v < free_until, v > free_until)
            a_free = np.where(towards, free_accel, 0.0)
            a_free = np.where(walked >= stop_after, -2.0, a_free)
            acc = np.where(free, a_free, acc)
        yaw_rate = np.zeros(n)
        for i, ag in scripted:
            yaw_rate[i] = sum(_yaw_rate_of(m, walked[i], v[i]) for m in ag.maneuvers)
        yaw_rate = np.where(v > 0.05, yaw_rate, 0.0)
        for name, val in (("x", x), ("y", y), ("yaw", yaw), ("speed", v), ("accel", acc), ("yaw_rate", yaw_rate)):
            out[name][k] = val
        # Midpoint integration of the unicycle model.
        v_new = np.maximum(v + acc * DT_S, 0.0)
        acc = (v_new - v) / DT_S
        out["accel"][k] = acc
        v_mid = 0.5 * (v + v_new)
        yaw_mid = yaw + 0.5 * yaw_rate * DT_S
        x = x + v_mid * np.cos(yaw_mid) * DT_S
        y = y + v_mid * np.sin(yaw_mid) * DT_S
        yaw = yaw + yaw_rate * DT_S
        walked = walked + v_mid * DT_S
        v = v_new
    return Tracks(t_s=np.arange(steps) * DT_S, **out)
