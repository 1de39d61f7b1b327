"""Scenario files (configs/scenarios/*.yaml): the road layout, the ego's plan, the actors and the static clutter.

A scenario is a recipe, not a scene: numeric fields may be a number or a [low, high] range that the world samples
per seed, so every seed gives a new scene of the same kind. Validation is strict (unknown keys are refused) so a typo
in a scenario file is an error with its location, not a silently ignored knob.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from mmbev.core.classes import CLASSES
from mmbev.core.sensors import CONFIG_DIR

SCENARIO_DIR = CONFIG_DIR / "scenarios"

# A number, or an inclusive [low, high] range sampled uniformly per seed.
Range = Union[float, tuple[float, float]]


class ScenarioError(ValueError):
    """A scenario file that cannot be read or does not validate; the message names the file and the field."""


def _check_range(value, name: str = "range"):
    if isinstance(value, tuple) and value[0] > value[1]:
        raise ValueError(f"{name}: low {value[0]} is above high {value[1]}")
    return value


def _check_reaction(value):
    """A reaction time (or range of them) within 0..5 s."""
    lo, hi = value if isinstance(value, tuple) else (value, value)
    if lo < 0 or hi > 5:
        raise ValueError(f"reaction_s must lie in 0..5 s, got {value}")
    return value


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Road(_Model):
    """A straight road: centre line from `start` along `heading_deg`; right-hand traffic (forward lanes on the right)."""
    start: tuple[float, float]
    heading_deg: float = 0.0
    length_m: float = Field(gt=10, le=2000)
    lanes_forward: int = Field(2, ge=0, le=6)
    lanes_backward: int = Field(2, ge=0, le=6)
    lane_width_m: float = Field(3.5, ge=2.5, le=5.0)
    parking_strip_m: float = Field(0.0, ge=0, le=6, description="kerb-side strip for parked cars, each side")
    sidewalk_m: float = Field(3.0, ge=0, le=10)
    crosswalks_at_m: tuple[float, ...] = Field((), description="zebra crossings at these distances along the road")

    @model_validator(mode="after")
    def _has_lanes(self):
        if self.lanes_forward + self.lanes_backward == 0:
            raise ValueError("a road needs at least one lane")
        for s in self.crosswalks_at_m:
            if not 0 <= s <= self.length_m:
                raise ValueError(f"crosswalk at {s} m lies outside the road (length {self.length_m} m)")
        return self


class ParkingLot(_Model):
    """A paved lot with rows of marked bays; `lot` actors are placed in the bays."""
    center: tuple[float, float]
    size_m: tuple[float, float] = Field(description="extent along and across the lot's heading")
    heading_deg: float = 0.0
    bay_width_m: float = Field(2.6, ge=2.0, le=4.0)
    bay_length_m: float = Field(5.2, ge=4.0, le=8.0)
    aisle_m: float = Field(7.0, ge=4.0, le=12.0, description="the drive aisle along the lot's centre line")


class Maneuver(_Model):
    """A scripted change of motion. accel: constant acceleration until a speed; turn: smooth yaw change over
    duration; lane_change: smooth lateral move by `lanes` lane widths (positive = to the left)."""
    kind: Literal["accel", "turn", "lane_change"]
    at_s: Range = 0.0
    after_m: Optional[Range] = Field(None, description="start once the agent has travelled this far (not at_s)")
    ego_within_m: Optional[Range] = Field(None, description="start once the ego comes this close (not at_s): a "
                                                            "threat timed to the ego, whatever its speed")
    accel_mps2: Range = 0.0
    until_speed_mps: Range = 0.0
    duration_s: Range = 3.0
    arc_m: Optional[Range] = Field(None, description="path length of a turn / lane change (else speed x duration)")
    angle_deg: Range = 0.0
    lanes: int = 0

    _r = field_validator("at_s", "after_m", "ego_within_m", "arc_m", "accel_mps2", "until_speed_mps", "duration_s", "angle_deg")(_check_range)

    @model_validator(mode="after")
    def _consistent(self):
        if self.kind == "accel" and self.accel_mps2 == 0.0:
            raise ValueError("an accel maneuver needs a non-zero accel_mps2")
        if self.kind == "turn" and self.angle_deg == 0.0:
            raise ValueError("a turn maneuver needs a non-zero angle_deg")
        if self.kind == "lane_change" and self.lanes == 0:
            raise ValueError("a lane_change maneuver needs non-zero lanes")
        return self


class Ego(_Model):
    road: int = 0
    lane: int = Field(0, ge=0, description="forward lane index, 0 = next to the centre line")
    start_s_m: Range = 20.0
    speed_mps: Range = 8.0
    desired_speed_mps: Optional[Range] = None  # defaults to the start speed
    maneuvers: tuple[Maneuver, ...] = ()
    reactive: bool = Field(True, description="brake for what is in the ego's path (IDM); false: keep the scripted "
                                             "speed profile whatever comes, as a logged drive's ego never reacts "
                                             "to what our perception sees")
    reaction_s: Range = Field(0.0, description="the ego acts on its leader as it was this long ago (late, hard "
                                               "braking)")

    _r = field_validator("start_s_m", "speed_mps", "desired_speed_mps", "reaction_s")(_check_range)

    _reaction = field_validator("reaction_s")(_check_reaction)


Placement = Literal["lane", "ahead", "parked", "sidewalk", "crossing", "roadside", "lot"]


class ActorGroup(_Model):
    """`count` actors of one class, placed by `placement`:
    lane: driving in a lane of `road` (direction forward/backward/any), s in s_range_m relative to the ego start;
    ahead: in the ego's road, `lane_offset` lanes left of the ego lane, `gap_m` ahead of the ego;
    parked: in the parking strip (or at the kerb), heading along the road; sidewalk: on a sidewalk, standing or
    walking along it; crossing: waiting at the kerb, then walking across the road (starts at a maneuver or
    `start_walk_s`); roadside: a line along a lane edge (cones, barriers, works vehicles); lot: in parking bays."""
    class_name: str = Field(alias="class")
    count: Union[int, tuple[int, int]] = 1
    placement: Placement
    road: int = 0
    side: Literal["right", "left", "both"] = "both"
    direction: Literal["forward", "backward", "any"] = "any"
    lane: Optional[int] = None
    lane_offset: int = 0
    gap_m: Range = 30.0
    s_range_m: tuple[float, float] = (-30.0, 80.0)
    speed_mps: Range = 0.0
    start_walk_s: Optional[Range] = None
    start_walk_ego_m: Optional[Range] = Field(None, description="crossing placement: step out once the ego comes "
                                                                "this close (not start_walk_s)")
    spacing_m: Range = 4.0
    lot: int = 0
    maneuvers: tuple[Maneuver, ...] = ()
    reactive: bool = Field(True, description="vehicles: brake for what is in their path (false: the scripted "
                                             "profile only -- a driver who misjudges)")
    reaction_s: Range = Field(0.0, description="vehicles: act on the leader as it was this long ago")
    lateral_m: Range = Field(0.0, description="lane / ahead placement: offset from the lane centre, + to the "
                                              "left (a motorcycle filtering on the lane line: half a lane)")
    mid_block: bool = Field(False, description="crossing placement: step out anywhere in s_range_m, never at a "
                                               "zebra, from between the parked cars (the parking strip) when the "
                                               "road has one")

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    _r = field_validator("gap_m", "speed_mps", "start_walk_s", "spacing_m", "reaction_s", "lateral_m",
                         "start_walk_ego_m")(_check_range)

    _reaction = field_validator("reaction_s")(_check_reaction)

    @field_validator("class_name")
    @classmethod
    def _known_class(cls, v):
        if v not in CLASSES:
            raise ValueError(f"unknown class {v!r}; expected one of {', '.join(CLASSES)}")
        return v

    @field_validator("count")
    @classmethod
    def _count(cls, v):
        lo, hi = (v, v) if isinstance(v, int) else v
        if lo < 0 or hi < lo or hi > 200:
            raise ValueError(f"count must be 0..200 (or an ordered range), got {v}")
        return v

    @field_validator("s_range_m")
    @classmethod
    def _s_range(cls, v):
        return _check_range(v, "s_range_m")


class Buildings(_Model):
    setback_m: Range = (1.0, 6.0)
    length_m: Range = (10.0, 30.0)
    depth_m: Range = (8.0, 16.0)
    height_m: Range = (6.0, 24.0)
    gap_m: Range = (0.0, 8.0)
    sides: Literal["right", "left", "both"] = "both"


class Clutter(_Model):
    roads: tuple[int, ...] = (0,)
    buildings: Optional[Buildings] = None
    pole_spacing_m: Optional[Range] = None
    tree_spacing_m: Optional[Range] = None
    walls: bool = False  # a continuous wall / guard rail instead of buildings (highways)
    # street furniture on the sidewalks, none of it annotated: bins, bollards, hydrants, sign posts, benches,
    # bushes and fence runs -- the small upright clutter a real street has and a detector must learn to ignore
    furniture_spacing_m: Optional[Range] = None


class Environment(_Model):
    ground: Literal["grass", "pavement", "dirt"] = "grass"
    sun_elevation_deg: Range = (20.0, 65.0)
    sun_azimuth_deg: Range = (0.0, 360.0)
    ambient: Range = (0.35, 0.55)
    exposure: Range = (0.85, 1.15)
    image_noise_std: Range = (1.5, 4.0)

    _r = field_validator("sun_elevation_deg", "sun_azimuth_deg", "ambient", "exposure", "image_noise_std")(_check_range)


class Scenario(_Model):
    name: str = Field(pattern=r"^[a-z0-9_\-]+$")
    description: str = ""
    duration_s: float = Field(20.0, gt=0, le=600)
    environment: Environment = Environment()
    roads: tuple[Road, ...] = Field(min_length=1)
    parking_lots: tuple[ParkingLot, ...] = ()
    ego: Ego = Ego()
    actors: tuple[ActorGroup, ...] = ()
    clutter: Clutter = Clutter()

    @model_validator(mode="after")
    def _references(self):
        if not 0 <= self.ego.road < len(self.roads):
            raise ValueError(f"ego.road {self.ego.road} does not exist ({len(self.roads)} roads)")
        if self.ego.lane >= self.roads[self.ego.road].lanes_forward:
            raise ValueError(f"ego.lane {self.ego.lane} does not exist on road {self.ego.road}")
        for i, a in enumerate(self.actors):
            if not 0 <= a.road < len(self.roads):
                raise ValueError(f"actors[{i}].road {a.road} does not exist")
            if a.placement == "lot" and not 0 <= a.lot < len(self.parking_lots):
                raise ValueError(f"actors[{i}].lot {a.lot} does not exist ({len(self.parking_lots)} lots)")
        for r in self.clutter.roads:
            if not 0 <= r < len(self.roads):
                raise ValueError(f"clutter.roads names road {r}, which does not exist")
        return self


def list_scenarios() -> list[str]:
    """Names of the scenario files shipped in configs/scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def load_scenario(name_or_path: Union[str, Path, Scenario]) -> Scenario:
    """A scenario by name (configs/scenarios/<name>.yaml) or by path; raises ScenarioError when it does not validate."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    text = str(name_or_path)
    path = Path(text)
    if not (text.endswith((".yaml", ".yml")) or path.exists()):
        path = SCENARIO_DIR / f"{text}.yaml"
        if not path.exists():
            raise ScenarioError(f"unknown scenario {text!r}; available: {', '.join(list_scenarios()) or 'none'}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ScenarioError(f"cannot read scenario {path}: {e}") from e
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {path} must be a mapping, got {type(data).__name__}")
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        parts = [f"{'.'.join(str(x) for x in err['loc']) or '<root>'}: {err['msg']}" for err in e.errors()]
        raise ScenarioError(f"invalid scenario {path}: " + "; ".join(parts)) from e
