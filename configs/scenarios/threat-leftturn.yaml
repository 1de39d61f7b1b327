# Threats at an urban 12 m/s with a non-reactive ego (a logged drive): oncoming cars turn left across the ego's
# lanes, a pedestrian steps out from behind a parked bus, a cyclist swerves out of the kerb lane. Not used in
# training (the threat suite).
name: threat-leftturn
description: City street at 11-12 m/s, non-reactive ego; oncoming cars turning left across it, a pedestrian from behind a bus, a cyclist swerving in
duration_s: 14
environment:
  ground: pavement
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 600
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.3
    parking_strip_m: 2.4
    sidewalk_m: 3.5
ego:
  road: 0
  lane: 0
  start_s_m: [148, 152]
  speed_mps: [11, 12]
  reactive: false
actors:
  - {class: bus, placement: parked, side: right, count: 1, s_range_m: [98, 100]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [106, 108], speed_mps: [1.8, 2.2], start_walk_ego_m: [32, 36]}
  # oncoming cars in the inner lane turn left across the ego's lanes as it comes
  - class: car
    placement: lane
    direction: backward
    lane: 0
    count: 1
    s_range_m: [70, 75]
    speed_mps: [8, 9]
    reactive: false
    maneuvers:
      - {kind: turn, ego_within_m: [40, 46], angle_deg: 90, arc_m: [14, 17]}
  - class: car
    placement: lane
    direction: backward
    lane: 0
    count: 1
    s_range_m: [165, 170]
    speed_mps: [8, 9]
    reactive: false
    maneuvers:
      - {kind: turn, ego_within_m: [40, 46], angle_deg: 90, arc_m: [14, 17]}
  - class: car
    placement: lane
    direction: backward
    lane: 0
    count: 1
    s_range_m: [255, 262]
    speed_mps: [8, 9]
    reactive: false
    maneuvers:
      - {kind: turn, ego_within_m: [40, 46], angle_deg: 90, arc_m: [14, 17]}
  - class: bicycle
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [120, 124]
    speed_mps: [4.5, 5.0]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [13, 16], duration_s: [1.4, 1.8], lanes: 1}
  - {class: car, placement: parked, side: both, count: [24, 34], s_range_m: [-30, 220]}
  - {class: car, placement: lane, direction: backward, lane: 1, count: [3, 6], s_range_m: [0, 350], speed_mps: [9, 12]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [10, 16], s_range_m: [-20, 220], speed_mps: [0.9, 1.5]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [3, 6], s_range_m: [-10, 220], speed_mps: 0}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 4], length_m: [12, 30], depth_m: [8, 16], height_m: [7, 24], gap_m: [0, 6]}
  pole_spacing_m: [18, 30]
  tree_spacing_m: [10, 22]
  furniture_spacing_m: [6, 14]
