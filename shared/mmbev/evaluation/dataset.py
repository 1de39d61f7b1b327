"""The nuScenes dataset side of an evaluation: the devkit-loaded `NuScenes` (with the tables it needs, its version
detected), each sample's ground truth in its ego frame (LIDAR_TOP ego pose), the ego velocity by least squares over
the scene's ego poses near the sample (or the velocity sidecar of a sim export), and the official splits."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from mmbev.core.classes import detection_class
from mmbev.config.schema import CriticalityConfig
from mmbev.coordinator.criticality import Criticality, classify
from mmbev.core.geometry import quat_to_rotmat

VELOCITY_SIDECAR = "velocities.json"
EGO_POSE_WINDOW_S = 0.6  # half-width of the ego-pose window for the ego velocity fit
# Tables the devkit needs in <dataroot>/<version>/ (NuScenes.__init__ loads each one).
REQUIRED_TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
                   "log", "scene", "sample", "sample_data", "sample_annotation", "map")


class EvaluationError(ValueError):
    """A dataset or results file that cannot be evaluated, with what is wrong."""


# ----------------------------------------------------------------------------------------------------------------
# Dataset loading
# ----------------------------------------------------------------------------------------------------------------

def detect_version(dataroot) -> str:
    """The version folder under dataroot (the one folder holding the devkit's tables, e.g. v1.0-mini)."""
    root = Path(dataroot)
    if not root.is_dir():
        raise EvaluationError(f"dataset folder {root} does not exist")
    candidates = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample.json").is_file())
    if not candidates:
        raise EvaluationError(f"no nuScenes version folder (a folder with sample.json) under {root}")
    if len(candidates) > 1:
        raise EvaluationError(f"several version folders under {root}: {candidates}; name one with --nusc-version")
    missing = [t for t in REQUIRED_TABLES if not (root / candidates[0] / f"{t}.json").is_file()]
    if missing:
        raise EvaluationError(f"{root / candidates[0]} lacks the tables {missing}")
    return candidates[0]


def load_nuscenes(dataroot, version: Optional[str] = None):
    """A devkit NuScenes instance for dataroot (version auto-detected when None)."""
    from nuscenes.nuscenes import NuScenes

    version = version or detect_version(dataroot)
    if not (Path(dataroot) / version / "sample.json").is_file():
        raise EvaluationError(f"no nuScenes tables in {Path(dataroot) / version}")
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except Exception as e:  # the devkit signals bad tables with asserts, KeyErrors and bare Exceptions alike
        raise EvaluationError(f"the devkit cannot load {dataroot} version {version}: {type(e).__name__}: {e}") from e


def load_velocity_sidecar(dataroot) -> Optional[dict]:
    """{annotation_token: (vx, vy) global m/s, or None} from <dataroot>/velocities.json, or None if absent."""
    path = Path(dataroot) / VELOCITY_SIDECAR
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvaluationError(f"cannot read {path}: {e}") from e
    if not isinstance(data, dict):
        raise EvaluationError(f"{path} must map annotation tokens to [vx, vy] or null")
    out: dict = {}
    for token, value in data.items():
        if value is None:
            out[token] = None
            continue
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise EvaluationError(f"{path}: entry {token!r} must be [vx, vy] or null, got {value!r}")
        out[token] = (float(value[0]), float(value[1]))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Ego motion and ego-frame ground truth
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EgoMotion:
    """Ego state at a sample: the LIDAR_TOP ego pose and the least-squares ego velocity around it."""
    translation: np.ndarray  # (3,) global
    rotation: np.ndarray  # (3, 3) ego -> global
    velocity_global: np.ndarray  # (3,) m/s; zeros when fewer than two poses fell in the window
    poses_used: int

    @property
    def velocity_ego(self) -> np.ndarray:
        return self.rotation.T @ self.velocity_global

    @property
    def speed(self) -> float:
        """Planar ego speed (m/s), what the braking cone depends on."""
        return float(np.hypot(self.velocity_global[0], self.velocity_global[1]))

    @property
    def velocity_known(self) -> bool:
        return self.poses_used >= 2


class EgoPoseIndex:
    """Each scene's ego poses (timestamp s, translation), gathered once from every sample_data row of the scene —
    keyframes and sweeps of every sensor, since each carries its own ego pose at its own stamp."""

    def __init__(self, nusc):
        self._nusc = nusc
        scene_of_sample = {s["token"]: s["scene_token"] for s in nusc.sample}
        poses: dict[str, dict[str, tuple[float, np.ndarray]]] = {}
        for sd in nusc.sample_data:
            scene = scene_of_sample.get(sd["sample_token"])
            if scene is None:
                continue
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            poses.setdefault(scene, {})[pose["token"]] = (pose["timestamp"] * 1e-6,
                                                          np.asarray(pose["translation"], dtype=float))
        self._stamps = {}
        self._translations = {}
        for scene, rows in poses.items():
            ordered = sorted(rows.values(), key=lambda r: r[0])
            self._stamps[scene] = np.array([r[0] for r in ordered])
            self._translations[scene] = np.array([r[1] for r in ordered]).reshape(-1, 3)

    def ego_motion(self, sample_token: str, window_s: float = EGO_POSE_WINDOW_S) -> EgoMotion:
        nusc = self._nusc
        sample = nusc.get("sample", sample_token)
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        t0 = sample["timestamp"] * 1e-6
        stamps = self._stamps.get(sample["scene_token"], np.zeros(0))
        translations = self._translations.get(sample["scene_token"], np.zeros((0, 3)))
        near = np.abs(stamps - t0) <= window_s
        velocity, used = fit_velocity(stamps[near] - t0, translations[near])
        return EgoMotion(translation=np.asarray(pose["translation"], dtype=float),
                         rotation=quat_to_rotmat(pose["rotation"]), velocity_global=velocity, poses_used=used)


def fit_velocity(times_s: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, int]:
    """Least-squares constant velocity through (t, position) rows: (velocity (D,), distinct stamps used).
    With fewer than two distinct stamps the velocity is unknown: zeros, and the count says so."""
    t = np.asarray(times_s, dtype=float)
    p = np.asarray(positions, dtype=float).reshape(t.shape[0], -1)
    distinct = int(np.unique(t).shape[0])
    if distinct < 2:
        return np.zeros(p.shape[1]), distinct
    dt = t - t.mean()
    velocity = (dt[:, None] * (p - p.mean(axis=0))).sum(axis=0) / float(dt @ dt)
    return velocity, distinct


@dataclass(frozen=True)
class SampleObjects:
    """The ten-class ground-truth boxes of one sample, in its ego frame."""
    sample_token: str
    annotation_tokens: list
    class_names: list
    centers_global: np.ndarray  # (N, 3)
    centers_ego: np.ndarray  # (N, 3)
    velocities_ego: np.ndarray  # (N, 2) object velocity in the ego frame (not relative); NaN when unknown
    num_points: np.ndarray  # (N,) lidar + radar points, as the devkit counts them
    ego: EgoMotion

    @property
    def relative_velocities_ego(self) -> np.ndarray:
        """Object velocity minus ego velocity (ego frame); an unknown object velocity counts as static."""
        ego_v = self.ego.velocity_ego[:2]
        obj_v = np.where(np.isnan(self.velocities_ego), 0.0, self.velocities_ego)
        return obj_v - ego_v

    @property
    def ranges_m(self) -> np.ndarray:
        return np.hypot(self.centers_ego[:, 0], self.centers_ego[:, 1])

    def criticality(self, cfg: CriticalityConfig) -> Criticality:
        return classify(self.centers_ego, self.relative_velocities_ego, self.class_names, self.ego.speed, cfg)


def sample_objects(nusc, sample_token: str, ego_index: EgoPoseIndex,
                   velocity_sidecar: Optional[Mapping] = None) -> SampleObjects:
    """Ground truth of one sample in its LIDAR_TOP ego frame. Object velocities come from the sidecar when it
    names the annotation (None there = unknown), else from the devkit's box_velocity (finite differences over
    the instance's annotations; NaN for a lone annotation)."""
    ego = ego_index.ego_motion(sample_token)
    tokens, names, centers, velocities, points = [], [], [], [], []
    for ann_token in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        name = detection_class(ann["category_name"])
        if name is None:
            continue
        if velocity_sidecar is not None and ann_token in velocity_sidecar:
            v = velocity_sidecar[ann_token]
            vxy = (math.nan, math.nan) if v is None else v
        else:
            vxy = tuple(nusc.box_velocity(ann_token)[:2])
        tokens.append(ann_token)
        names.append(name)
        centers.append(ann["translation"])
        velocities.append(vxy)
        points.append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
    centers_global = np.asarray(centers, dtype=float).reshape(-1, 3)
    centers_ego = (centers_global - ego.translation) @ ego.rotation
    vel_global = np.asarray(velocities, dtype=float).reshape(-1, 2)
    # Rotate (vx, vy, 0) into the ego frame; NaN rows stay NaN.
    vel3 = np.concatenate([vel_global, np.zeros((vel_global.shape[0], 1))], axis=1)
    velocities_ego = (vel3 @ ego.rotation)[:, :2]
    return SampleObjects(sample_token=sample_token, annotation_tokens=tokens, class_names=names,
                         centers_global=centers_global, centers_ego=centers_ego, velocities_ego=velocities_ego,
                         num_points=np.asarray(points, dtype=int), ego=ego)


# ----------------------------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------------------------

def default_eval_set(version: str, dataroot=None) -> str:
    """The split a dataset names for itself (<version>/splits.json with one split, as mmbev exports write), else
    the devkit's customary validation split for the version name."""
    if dataroot is not None:
        splits_file = Path(dataroot) / version / "splits.json"
        if splits_file.is_file():
            try:
                splits = json.loads(splits_file.read_text())
            except ValueError as e:
                raise EvaluationError(f"{splits_file} is not valid JSON: {e}") from None
            if isinstance(splits, dict) and len(splits) == 1:
                return next(iter(splits))
    if version.endswith("mini"):
        return "mini_val"
    if version.endswith("trainval"):
        return "val"
    if version.endswith("test"):
        return "test"
    raise EvaluationError(f"no default split for version {version!r}; pass --eval-set (a splits.json split)")


def split_scene_names(nusc, eval_set: str) -> list:
    """Scene names of a split exactly as the devkit resolves them: a predefined split (nuscenes/utils/splits.py,
    which must suit the version, as load_gt asserts) or a custom one from <dataroot>/<version>/splits.json."""
    from nuscenes.utils.splits import create_splits_scenes, is_predefined_split

    if is_predefined_split(eval_set):
        compatible = {"train": "trainval", "val": "trainval", "train_detect": "trainval", "train_track": "trainval",
                      "mini_train": "mini", "mini_val": "mini", "test": "test"}[eval_set]
        if not nusc.version.endswith(compatible):
            raise EvaluationError(f"split {eval_set!r} needs a version ending in {compatible!r}, "
                                  f"the dataset is {nusc.version!r}")
        return list(create_splits_scenes()[eval_set])
    path = Path(nusc.dataroot) / nusc.version / "splits.json"
    if not path.is_file():
        raise EvaluationError(f"split {eval_set!r} is not a predefined nuScenes split and {path} does not exist")
    try:
        custom = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvaluationError(f"cannot read {path}: {e}") from e
    if not isinstance(custom, dict) or eval_set not in custom:
        known = sorted(custom) if isinstance(custom, dict) else []
        raise EvaluationError(f"split {eval_set!r} not in {path} (it has {known})")
    if not isinstance(custom[eval_set], list) or not all(isinstance(s, str) for s in custom[eval_set]):
        raise EvaluationError(f"split {eval_set!r} in {path} must be a list of scene names")
    return list(custom[eval_set])


def split_sample_tokens(nusc, eval_set: str) -> list:
    """Sample tokens of the split's scenes, in the dataset's sample order; refuses an empty split."""
    scenes = set(split_scene_names(nusc, eval_set))
    tokens = [s["token"] for s in nusc.sample if nusc.get("scene", s["scene_token"])["name"] in scenes]
    if not tokens:
        from nuscenes.utils.splits import create_splits_scenes

        have = sorted({sc["name"] for sc in nusc.scene})
        holding = [name for name, names in create_splits_scenes().items() if set(names) & set(have)]
        raise EvaluationError(f"split {eval_set!r} holds none of this dataset's scenes {have[:10]}"
                              f"{' ...' if len(have) > 10 else ''}"
                              + (f"; nuScenes splits that do: {holding}" if holding else ""))
    return tokens


def load_split(dataroot, version: Optional[str], eval_set: Optional[str]) -> tuple:
    """(the devkit's NuScenes, the split evaluated -- eval_set or the version's default --, its sample tokens)."""
    nusc = load_nuscenes(dataroot, version)
    eval_set = eval_set or default_eval_set(nusc.version, dataroot)
    return nusc, eval_set, split_sample_tokens(nusc, eval_set)

