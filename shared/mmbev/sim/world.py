"""The synthetic world: a scenario + seed -> a deterministic, time-continuous scene with nuScenes-like sensors.

Frames: global = the map (z up, ground z = 0); the ego frame's origin is on the ground under the rear axle and the
ego pose is yaw-only with z = 0; boxes are in the global frame with the geometric centre (z = h / 2 on the ground).

Ground-truth definitions (as nuScenes defines them where it does):
- num_lidar_pts: the number of points of the actual cast sweep inside the annotated box (points taken to the global
  frame with the sweep's ego pose), like nuScenes' sample_annotation.num_lidar_pts.
- visibility: the fraction of sample points (a 3 x 3 grid on each of the box's faces that face the LiDAR, bottom
  excluded) that the LiDAR at the sweep stamp sees unoccluded: the ray to the point meets this box first and lies
  inside the LiDAR's range and elevation field of view. 0 = fully hidden or out of range, 1 = fully visible.
- Boxes in a GroundTruth: every actor within MAX_RANGE_M (BEV) of the ego, including those with no points (filter
  on num_lidar_pts / visibility downstream as nuScenes' evaluation does).
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Iterator, Optional, Union

import numpy as np

from mmbev.core import tokens
from mmbev.core.classes import default_attribute
from mmbev.config.schema import SimConfig
from mmbev.core.geometry import invert_transform, transform_points, yaw_to_quat
from mmbev.core.sensors import LIDAR, Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, Rig, load_rig
from mmbev.sim import kernels
from mmbev.sim import lidar as lidar_model
from mmbev.sim.camera import CameraModel, Lighting, render, scaled_intrinsic
from mmbev.sim.layout import KIND_CANOPY, Ground, Solids
from mmbev.sim.motion import simulate
from mmbev.sim.scenario import Scenario, load_scenario
from mmbev.sim.spawn import build_scene, draw

START_NS = 1_700_000_000_000_000_000
EGO = "EGO"
N_SECTORS = 35  # 1085 azimuth steps = 35 sectors x 31 steps; each sector cast at its own time (1.4 ms apart)
GT_RANGE_M = lidar_model.MAX_RANGE_M
_SAMPLE_FRACTIONS = np.array([-1 / 3, 0.0, 1 / 3])


def _seed_of(*parts) -> np.random.SeedSequence:
    """Independent, reproducible random streams per purpose, derived from the world seed and names."""
    return np.random.SeedSequence([zlib.crc32("/".join(str(p) for p in parts).encode())])


class World:
    def __init__(self, scenario: Union[Scenario, str], seed: int, rig: Optional[Rig] = None,
                 sim: Optional[SimConfig] = None):
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.scenario = load_scenario(scenario)
        self.scenario_name = self.scenario.name
        self.seed = int(seed)
        self.scene = tokens.scene_name(self.scenario_name, self.seed)
        self.rig = rig or load_rig()
        if LIDAR not in self.rig.sensors:
            raise ValueError(f"the rig has no {LIDAR}")
        self.sim = sim or SimConfig()
        self.start_ns = START_NS
        self.duration_s = float(self.scenario.duration_s)
        rng = np.random.default_rng(_seed_of(self.scenario_name, self.seed, "scene"))
        self._scene = build_scene(self.scenario, rng)
        self._lighting = self._sample_lighting(np.random.default_rng(_seed_of(self.scenario_name, self.seed, "light")))
        self.ground = Ground(self.scenario, salt=self.seed % 100003)
        self._tracks = None
        self._tracks_span = 0.0
        self._last_state = None
        self._ensure_tracks(self.duration_s)
        self._cameras: dict[str, CameraModel] = {}
        self._lidar_to_ego = self.rig[LIDAR].sensor_to_ego
        self._beams, self._azimuths, self._rings = lidar_model.beam_directions()
        steps = lidar_model.N_AZIMUTH // N_SECTORS
        self._ring_of_ray = np.tile(self._rings, steps).astype(np.float32)  # within a sector, in firing order
        kinds = self._scene.appearance.kind
        self._body_scale = lidar_model.body_scale(kinds)
        self._return_prob = lidar_model.return_probabilities(
            np.random.default_rng(_seed_of(self.scenario_name, self.seed, "materials")), kinds)
        self._ring_drop = lidar_model.ring_drop_rates(np.random.default_rng(_seed_of(self.scenario_name, self.seed,
                                                                                 "beams")))
        self._schedule_cache: dict[float, list] = {}
        self._key_lookup: dict[tuple[str, int], Optional[int]] = {}
        self.schedule(self.duration_s)
        self.instance_ids = [tokens.make_token(self.scene, "instance", i) for i in range(len(self._scene.agents) - 1)]

    def __getstate__(self) -> dict:
        """Picklable without the per-camera models (large, rebuilt on first use): the live source hands its built
        world to its render workers instead of each building it again."""
        state = dict(self.__dict__)
        state["_cameras"] = {}
        state["_last_state"] = None
        return state

    # ----- scene content -------------------------------------------------------------------------------------
    def _sample_lighting(self, rng) -> Lighting:
        env = self.scenario.environment
        el, az = np.radians(draw(rng, env.sun_elevation_deg)), np.radians(draw(rng, env.sun_azimuth_deg))
        sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        warm = rng.uniform(-0.06, 0.06)
        tint = np.array([1.0 - warm, 1.0, 1.0 + warm], np.float32)
        haze = rng.uniform(0.0, 1.0)
        zenith = np.array([0.80, 0.55, 0.35]) * (1 - 0.4 * haze) + 0.4 * haze * np.array([0.75, 0.72, 0.70])
        horizon = np.array([0.92, 0.85, 0.78]) * rng.uniform(0.9, 1.05)
        return Lighting(sun_dir=sun, ambient=draw(rng, env.ambient), exposure=draw(rng, env.exposure), tint=tint,
                        noise_std=draw(rng, env.image_noise_std), sky_zenith=zenith.astype(np.float32),
                        sky_horizon=np.clip(horizon, 0, 1).astype(np.float32))

    def _ensure_tracks(self, duration_s: float):
        if self._tracks is None or duration_s + 0.5 > self._tracks_span:
            # The integration is causal and deterministic, so a longer run repeats the shorter one's prefix.
            self._tracks_span = max(duration_s + 1.0, self._tracks_span * 1.5)
            self._tracks = simulate(self._scene.agents, self._tracks_span)
            self._last_state = None

    def _t(self, t_ns: int) -> float:
        t = (int(t_ns) - self.start_ns) / 1e9
        if t < -1.0:
            raise ValueError(f"stamp {t_ns} is before the world's start {self.start_ns}")
        self._ensure_tracks(t)
        return max(t, 0.0)

    def _state(self, t_s: float) -> dict:
        if self._last_state is None or self._last_state[0] != t_s:  # a frame's solids and ego pose ask twice
            self._last_state = (t_s, self._tracks.at(t_s))
        return self._last_state[1]

    def ego_state(self, t_ns: int) -> EgoState:
        st = self._state(self._t(t_ns))
        x, y, yaw, v = st["x"][0], st["y"][0], st["yaw"][0], st["speed"][0]
        pose = EgoPose(stamp_ns=int(t_ns), translation=np.array([x, y, 0.0]), rotation=yaw_to_quat(yaw))
        return EgoState(stamp_ns=int(t_ns), pose=pose, velocity=np.array([v * np.cos(yaw), v * np.sin(yaw), 0.0]),
                        speed=float(v), yaw_rate=float(st["yaw_rate"][0]), acceleration=float(st["accel"][0]))

    def _ego_pose(self, t_ns: int) -> EgoPose:
        return self.ego_state(t_ns).pose

    def _actor_geometry(self, st: dict):
        agents = self._scene.agents[1:]
        sizes = np.array([a.size_wlh for a in agents]).reshape(-1, 3)
        centers = np.stack([st["x"][1:], st["y"][1:], sizes[:, 2] / 2], axis=1)
        return centers, sizes, st["yaw"][1:], st["speed"][1:]

    def boxes_at(self, t_ns: int) -> list[Box3D]:
        st = self._state(self._t(t_ns))
        centers, sizes, yaws, speeds = self._actor_geometry(st)
        boxes = []
        for i, agent in enumerate(self._scene.agents[1:]):
            v = float(speeds[i])
            boxes.append(Box3D(class_name=agent.class_name, center=centers[i].copy(), size_wlh=sizes[i].copy(),
                               yaw=float(np.arctan2(np.sin(yaws[i]), np.cos(yaws[i]))),
                               velocity=np.array([v * np.cos(yaws[i]), v * np.sin(yaws[i])]),
                               instance_id=self.instance_ids[i],
                               attribute=default_attribute(agent.class_name, v > 0.2)))
        return boxes

    def _solids(self, t_s: float, inset: float = 0.0, lidar: bool = False) -> tuple[Solids, int]:
        """Actors (first, in agent order) plus static clutter, as boxes at time t_s; returns (solids, n_actors).
        lidar: the actors as the LiDAR sees them (lidar_model.body_scale: a pedestrian narrower than its box)."""
        centers, sizes, yaws, _ = self._actor_geometry(self._state(t_s))
        app = self._scene.appearance
        if lidar:
            sizes = np.asarray(sizes, float) * self._body_scale
        actors = Solids(center=centers, size_wlh=np.maximum(sizes - 2 * inset, 0.02), yaw=np.asarray(yaws, float),
                        kind=app.kind, color=app.color, color2=app.color2, reflectivity=app.reflectivity)
        return Solids.concat([actors, self._scene.clutter]), len(yaws)

    # ----- LiDAR ---------------------------------------------------------------------------------------------
    def _lidar_to_global(self, t_ns: int) -> np.ndarray:
        return self._ego_pose(t_ns).ego_to_global @ self._lidar_to_ego

    def cast_sweep(self, stamp_ns: int):
        """The raw sweep ending at stamp_ns: points (N, 5) in the sensor frame at stamp_ns, per-point dt (N,),
        and the id of what each point hit (actor index, or -1 ground, or >= n_actors for clutter)."""
        stamp_ns = int(stamp_ns)
        period_ns = int(round(1e9 / self.sim.lidar_hz))
        rng = np.random.default_rng(_seed_of(self.scene, "lidar", stamp_ns))
        steps = lidar_model.N_AZIMUTH // N_SECTORS
        # Every sector's instant, ego pose and actor positions at once (the clutter does not move).
        t_ns = stamp_ns - period_ns + ((np.arange(N_SECTORS) + 0.5) * period_ns / N_SECTORS).astype(np.int64)
        t_s = np.array([self._t(t) for t in t_ns])
        st = self._tracks.at_many(t_s)
        c, s = np.cos(st["yaw"][:, 0]), np.sin(st["yaw"][:, 0])
        e2g = np.zeros((N_SECTORS, 4, 4))
        e2g[:, 0, 0], e2g[:, 0, 1], e2g[:, 1, 0], e2g[:, 1, 1] = c, -s, s, c
        e2g[:, 2, 2] = e2g[:, 3, 3] = 1.0
        e2g[:, 0, 3], e2g[:, 1, 3] = st["x"][:, 0], st["y"][:, 0]
        l2g = e2g @ self._lidar_to_ego
        origins = np.ascontiguousarray(l2g[:, :3, 3])
        blocks = self._beams.reshape(N_SECTORS, steps * lidar_model.N_RINGS, 3)
        dirs = np.ascontiguousarray(np.matmul(blocks, l2g[:, :3, :3].transpose(0, 2, 1)))
        mid = dirs[:, dirs.shape[1] // 2 - 16]
        mid_az = np.arctan2(mid[:, 1], mid[:, 0])
        solids, n_actors = self._solids(float(t_s[-1]), inset=lidar_model.GEOMETRY_INSET_M, lidar=True)
        centers = np.repeat(solids.center[None], N_SECTORS, axis=0)
        yaws = np.repeat(solids.yaw[None], N_SECTORS, axis=0)
        centers[:, :n_actors, 0], centers[:, :n_actors, 1] = st["x"][:, 1:], st["y"][:, 1:]
        yaws[:, :n_actors] = st["yaw"][:, 1:]
        half = np.ascontiguousarray(solids.size_wlh[:, [1, 0, 2]] / 2)
        rng_t, hit, cos_inc = kernels.cast_sweep(origins, dirs, centers, half, yaws, mid_az,
                                                 np.pi / N_SECTORS + 0.02, lidar_model.MAX_RANGE_M)
        p, dirs_ok, rng_t, hit, cos_inc, ring, dts = kernels.compact_returns(
            origins, dirs, rng_t, hit, cos_inc, self._ring_of_ray, ((t_ns - stamp_ns) / 1e9).astype(np.float32),
            lidar_model.MIN_RANGE_M)
        # Returns of the whole revolution at once: reflectivity, dropout, range noise and intensity.
        on_ground = hit == lidar_model.HIT_GROUND
        refl = solids.reflectivity[np.maximum(hit, 0)]  # appearance is static: any sector's solids do
        if on_ground.any():
            refl[on_ground] = self.ground.appearance(p[on_ground, 0], p[on_ground, 1])[1]
        canopy = ~on_ground & (solids.kind[np.maximum(hit, 0)] == KIND_CANOPY)
        keep = kernels.dropout_mask(rng_t, refl, canopy, rng.random(len(hit)), lidar_model.BASE_DROPOUT)
        keep &= rng.random(len(hit)) >= self._ring_drop[ring.astype(np.int64)]  # this unit's weak beams
        on_actor = (hit >= 0) & (hit < n_actors)  # glass, dark paint, clothes: an actor's own return probability
        keep[on_actor] &= rng.random(int(on_actor.sum())) < self._return_prob[hit[on_actor]]
        n_keep = int(keep.sum())
        noise = rng.normal(0, lidar_model.RANGE_NOISE_STD_M, n_keep)
        gain = lidar_model.intensity_gain(rng, ~on_ground[keep])
        g2l = invert_transform(self._lidar_to_global(stamp_ns))
        points = kernels.emit_points(p, dirs_ok, refl, cos_inc, ring, keep, noise, lidar_model.RANGE_NOISE_CLIP_M,
                                     gain, g2l)
        return points, dts[keep], hit[keep]

    def _visibility(self, stamp_ns: int, boxes: list[Box3D], index: list[int]) -> np.ndarray:
        if not boxes:
            return np.zeros(0)
        t_s = self._t(stamp_ns)
        solids, _ = self._solids(t_s)
        origin = self._lidar_to_global(stamp_ns)[:3, 3]
        targets, owner = [], []
        fx, fy = np.meshgrid(_SAMPLE_FRACTIONS, _SAMPLE_FRACTIONS)
        fx, fy = fx.ravel(), fy.ravel()
        for b_i, (box, ai) in enumerate(zip(boxes, index)):
            w, l, h = box.size_wlh
            c, s = np.cos(box.yaw), np.sin(box.yaw)
            rel = origin - box.center
            lx, ly, lz = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]
            faces = []
            if abs(lx) > l / 2:
                faces.append(np.stack([np.full(9, np.sign(lx) * l / 2 * 0.98), fx * w, fy * h], 1))
            if abs(ly) > w / 2:
                faces.append(np.stack([fx * l, np.full(9, np.sign(ly) * w / 2 * 0.98), fy * h], 1))
            if lz > h / 2:
                faces.append(np.stack([fx * l, fy * w, np.full(9, h / 2 * 0.98)], 1))
            if not faces:
                continue
            loc = np.concatenate(faces)
            g = np.stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]], 1) + box.center
            targets.append(g)
            owner.append(np.full(len(g), b_i))
        vis = np.zeros(len(boxes))
        if not targets:
            return vis
        targets = np.concatenate(targets)
        owner = np.concatenate(owner)
        d = targets - origin
        dist = np.linalg.norm(d, axis=1)
        dirs = d / dist[:, None]
        _, hit, _ = lidar_model.cast_rays(origin, dirs, solids.center, solids.size_wlh, solids.yaw,
                                          max_range=lidar_model.MAX_RANGE_M)
        elev = np.degrees(np.arcsin(dirs[:, 2]))
        index_arr = np.asarray(index)
        seen = (hit == index_arr[owner]) & (dist < lidar_model.MAX_RANGE_M) \
            & (elev >= lidar_model.ELEVATION_BOTTOM_DEG) & (elev <= lidar_model.ELEVATION_TOP_DEG)
        total = np.bincount(owner, minlength=len(boxes))
        good = np.bincount(owner, weights=seen.astype(float), minlength=len(boxes))
        with np.errstate(invalid="ignore", divide="ignore"):
            vis = np.where(total > 0, good / np.maximum(total, 1), 0.0)
        return vis

    def ground_truth(self, stamp_ns: int, points_sensor: np.ndarray) -> GroundTruth:
        ego = self._ego_pose(stamp_ns)
        all_boxes = self.boxes_at(stamp_ns)
        index = [i for i, b in enumerate(all_boxes)
                 if np.hypot(*(b.center[:2] - ego.translation[:2])) <= GT_RANGE_M]
        boxes = [all_boxes[i] for i in index]
        p_global = transform_points(self._lidar_to_global(stamp_ns), points_sensor[:, :3])
        if boxes:
            counts = lidar_model.count_points_in_boxes(p_global, np.array([b.center for b in boxes]),
                                                       np.array([b.size_wlh for b in boxes]),
                                                       np.array([b.yaw for b in boxes]))
            for b, n in zip(boxes, counts):
                b.num_lidar_pts = int(n)
        for b, v in zip(boxes, self._visibility(stamp_ns, boxes, index)):
            b.visibility = float(v)
        sample_index = self._key_lookup.get((LIDAR, int(stamp_ns)))
        return GroundTruth(stamp_ns=int(stamp_ns), boxes=boxes, sample_index=sample_index,
                           sample_token=tokens.sample_token(self.scene, sample_index) if sample_index is not None
                           else "")

    def lidar_sweep(self, t_ns: int, truth: bool = True) -> tuple[LidarSweep, Optional[GroundTruth]]:
        """The sweep that ends at t_ns (points in LIDAR_TOP's frame at t_ns) and its ground truth (None with
        truth=False: a third of a sweep's cost is its truth's point counts and visibility)."""
        points, dts, _ = self.cast_sweep(t_ns)
        sample_index = self._key_lookup.get((LIDAR, int(t_ns)))
        sweep = LidarSweep(channel=LIDAR, stamp_ns=int(t_ns), points=points, ego_pose=self._ego_pose(t_ns),
                           is_key_frame=sample_index is not None, sample_index=sample_index, point_dt_s=dts)
        return sweep, self.ground_truth(t_ns, points) if truth else None

    # ----- cameras -------------------------------------------------------------------------------------------
    def camera_model(self, channel: str) -> CameraModel:
        if channel not in self._cameras:
            if channel not in self.rig.cameras:
                raise ValueError(f"unknown camera {channel!r}; the rig has {', '.join(self.rig.cameras)}")
            self._cameras[channel] = CameraModel(self.rig[channel], self.sim.image_width, self.sim.image_height,
                                                 self._lighting, noise_seed=_seed_of(self.scene, "noise", channel))
        return self._cameras[channel]

    def rendered_rig(self) -> Rig:
        """The rig as the world renders it: each camera's intrinsics and image size scaled to sim.image_width x
        sim.image_height (the rig itself when that is its own size), so K always matches the images."""
        sensors = {}
        for ch, cal in self.rig.sensors.items():
            if cal.modality == "camera" and (cal.width, cal.height) != (self.sim.image_width, self.sim.image_height):
                k = scaled_intrinsic(cal, self.sim.image_width, self.sim.image_height)  # no camera model needed
                cal = dataclasses.replace(cal, intrinsic=k, width=self.sim.image_width,
                                          height=self.sim.image_height)
            sensors[ch] = cal
        return Rig(sensors=sensors, vehicle=self.rig.vehicle)

    def camera_intrinsic(self, channel: str) -> np.ndarray:
        """K for the rendered resolution (the rig's K scaled when sim.image_width/height differ from 1600x900)."""
        return self.camera_model(channel).K

    def camera_frame(self, channel: str, t_ns: int, depth: bool = False) -> CameraFrame:
        cam = self.camera_model(channel)
        t_s = self._t(t_ns)
        pose = self._ego_pose(t_ns)
        solids, _ = self._solids(t_s)
        yaw = float(np.arctan2(pose.ego_to_global[1, 0], pose.ego_to_global[0, 0]))
        frame_seed = zlib.crc32(f"{self.scene}/{channel}/{int(t_ns)}".encode())
        image, depth_map = render(cam, self.ground, solids, pose.global_to_ego, yaw, pose.translation[:2],
                                  frame_seed, depth)
        sample_index = self._key_lookup.get((channel, int(t_ns)))
        return CameraFrame(channel=channel, stamp_ns=int(t_ns), image=image, ego_pose=pose,
                           is_key_frame=sample_index is not None, sample_index=sample_index, depth=depth_map)

    # ----- clocks --------------------------------------------------------------------------------------------
    def camera_phase_s(self, channel: str) -> float:
        """When in a LiDAR revolution the camera fires: as the spinning head sweeps across its optical axis."""
        axis_ego = self.rig[channel].sensor_to_ego[:3, 2]
        axis_lidar = self._lidar_to_ego[:3, :3].T @ axis_ego
        az = np.arctan2(axis_lidar[1], axis_lidar[0])
        frac = ((np.pi - az) % (2 * np.pi)) / (2 * np.pi)
        return frac / self.sim.lidar_hz

    def _events(self, duration_s: float) -> list:
        key = round(float(duration_s), 6)
        if key in self._schedule_cache:
            return self._schedule_cache[key]
        sigma = self.sim.clock_jitter_ms * 1e-3
        end = duration_s
        events = []  # (stamp_ns, channel order, channel, index, sample_index)

        # Random streams drawn in a fixed order and length-independent per channel, so a longer schedule keeps a
        # shorter one's events.
        n_max = int(np.ceil(max(end, 1.0) * 500)) + 10
        t_ego = 1.0 / self.sim.ego_hz
        for k in range(int(np.floor(end / t_ego + 1e-9)) + 1):
            events.append((self.start_ns + int(round(k * t_ego * 1e9)), 0, EGO, k, None))
        period = 1.0 / self.sim.lidar_hz
        every = max(int(round(self.sim.lidar_hz / self.sim.keyframe_hz)), 1)
        lrng = np.random.default_rng(_seed_of(self.scene, "clock", LIDAR))
        lj = np.clip(lrng.normal(0, sigma, n_max), -min(3 * sigma, period / 4), min(3 * sigma, period / 4)) \
            if sigma > 0 else np.zeros(n_max)
        ldrop = lrng.random(n_max) < self.sim.lidar_dropout
        lidar_key = []
        k = 0
        while (k + 1) * period <= end + 1e-9:
            stamp = self.start_ns + int(round(((k + 1) * period + lj[k]) * 1e9))
            if not ldrop[k]:
                sample = k // every if k % every == 0 else None
                events.append((stamp, 1, LIDAR, k, sample))
                if sample is not None:
                    lidar_key.append((stamp, sample))
            k += 1
        for ci, cam in enumerate(self.rig.cameras):
            crng = np.random.default_rng(_seed_of(self.scene, "clock", cam))
            cperiod = 1.0 / self.sim.camera_hz
            cj = np.clip(crng.normal(0, sigma, n_max), -min(3 * sigma, cperiod / 4), min(3 * sigma, cperiod / 4)) \
                if sigma > 0 else np.zeros(n_max)
            cdrop = crng.random(n_max) < self.sim.camera_dropout
            phase = self.camera_phase_s(cam)
            stamps = []
            k = 0
            while phase + k * cperiod <= end + 1e-9:
                if not cdrop[k]:
                    stamps.append((self.start_ns + int(round((phase + k * cperiod + cj[k]) * 1e9)), k))
                k += 1
            key_of = {}
            if stamps:
                arr = np.array([s for s, _ in stamps])
                for lstamp, sample in lidar_key:
                    key_of[int(np.argmin(np.abs(arr - lstamp)))] = sample
            for idx, (stamp, k) in enumerate(stamps):
                events.append((stamp, 2 + ci, cam, k, key_of.get(idx)))
        events.sort(key=lambda e: (e[0], e[1]))
        self._schedule_cache[key] = events
        for stamp, _, channel, _, sample in events:
            if channel != EGO:
                self._key_lookup[(channel, stamp)] = sample
        return events

    def schedule(self, duration_s: Optional[float] = None) -> list[tuple[int, str]]:
        """Sorted (stamp_ns, channel) sensor events: LIDAR_TOP (sweep end), CAM_* (exposure), EGO."""
        duration = self.duration_s if duration_s is None else float(duration_s)
        if duration <= 0:
            raise ValueError(f"duration must be positive, got {duration}")
        return [(e[0], e[2]) for e in self._events(duration)]

    def stream(self, duration_s: Optional[float] = None, depth: bool = False,
               cameras: bool = True) -> Iterator:
        """Time-ordered EgoState / LidarSweep / GroundTruth (right after its sweep) / CameraFrame messages."""
        duration = self.duration_s if duration_s is None else float(duration_s)
        self.schedule(duration)
        for stamp, _, channel, _, _ in self._events(round(duration, 6)):
            if channel == EGO:
                yield self.ego_state(stamp)
            elif channel == LIDAR:
                sweep, gt = self.lidar_sweep(stamp)
                yield sweep
                yield gt
            elif cameras:
                yield self.camera_frame(channel, stamp, depth=depth)
