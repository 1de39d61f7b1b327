"""The ten nuScenes detection classes, in the one order the whole project uses.

Index order follows the nuScenes detection challenge (and mmdetection3d / BEVFusion configs):
0 car, 1 truck, 2 construction_vehicle, 3 bus, 4 trailer, 5 barrier, 6 motorcycle, 7 bicycle,
8 pedestrian, 9 traffic_cone.
"""
from __future__ import annotations

CLASSES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}

# Criticality groups (DESIGN section 1): vulnerable road users get the short TTC threshold, motorized the long
# one, static classes are geometry-critical only.
VULNERABLE = frozenset({"pedestrian", "bicycle", "motorcycle"})
MOTORIZED = frozenset({"car", "truck", "construction_vehicle", "bus", "trailer"})
STATIC = frozenset({"barrier", "traffic_cone"})

# Detection class -> the nuScenes category name an export writes (the devkit maps it back with
# nuscenes.eval.detection.utils.category_to_detection_name).
CATEGORY_OF_CLASS = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "construction_vehicle": "vehicle.construction",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "barrier": "movable_object.barrier",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
}

# nuScenes category -> detection class (the devkit's table, so reading real nuScenes needs no devkit import).
_DETECTION_OF_CATEGORY = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}


def detection_class(category_name: str) -> str | None:
    """The detection class of a nuScenes category, or None for categories outside the ten."""
    return _DETECTION_OF_CATEGORY.get(category_name)


# Mean box size (w, l, h) in metres per class, nuScenes-like; the world samples around these.
MEAN_SIZE_WLH = {
    "car": (1.95, 4.62, 1.73),
    "truck": (2.51, 6.93, 2.84),
    "construction_vehicle": (2.85, 6.37, 3.19),
    "bus": (2.94, 11.19, 3.47),
    "trailer": (2.90, 12.29, 3.87),
    "barrier": (2.53, 0.50, 0.98),
    "motorcycle": (0.77, 2.11, 1.47),
    "bicycle": (0.60, 1.70, 1.28),
    "pedestrian": (0.67, 0.73, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
}

# nuScenes default attribute per class for a moving / still object (the results format wants one).
def default_attribute(name: str, moving: bool) -> str:
    if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        return "vehicle.moving" if moving else "vehicle.parked"
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""
