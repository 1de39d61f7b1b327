# Four-way junction of two 2+2 roads; the ego turns left through cross traffic, pedestrians on the zebras.
name: intersection
description: Junction with cross traffic and a turning ego
duration_s: 16
environment:
  ground: grass
roads:
  - start: [-100, 0]
    heading_deg: 0
    length_m: 260
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.5
    parking_strip_m: 2.2
    sidewalk_m: 3.0
    crosswalks_at_m: [127.5, 152.5]
  - start: [40, -120]
    heading_deg: 90
    length_m: 240
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.5
    sidewalk_m: 3.0
    crosswalks_at_m: [108.5, 131.5]
ego:
  road: 0
  lane: 0
  start_s_m: [100, 101]
  speed_mps: [7, 8]
  desired_speed_mps: [8, 9]
  maneuvers:
    - {kind: accel, after_m: 12, accel_mps2: -1.5, until_speed_mps: 5}
    - {kind: turn, after_m: [28.5, 29.5], arc_m: [17, 19], angle_deg: 90}
    - {kind: accel, after_m: 50, accel_mps2: 1.5, until_speed_mps: 8}
actors:
  - {class: car, placement: parked, side: both, count: [4, 8], s_range_m: [-60, 10]}
  - {class: car, placement: lane, road: 1, direction: any, count: [4, 8], s_range_m: [10, 90], speed_mps: [8, 12]}
  - {class: car, placement: lane, road: 1, direction: any, count: [2, 4], s_range_m: [150, 230], speed_mps: [8, 12]}
  - {class: truck, placement: lane, road: 1, direction: any, count: [0, 1], s_range_m: [20, 80], speed_mps: [8, 10]}
  - {class: bus, placement: lane, road: 1, direction: backward, count: [0, 1], s_range_m: [150, 230], speed_mps: [7, 9]}
  - {class: car, placement: lane, direction: backward, count: [2, 5], s_range_m: [60, 140], speed_mps: [7, 10]}
  - {class: motorcycle, placement: lane, road: 1, direction: any, count: [0, 2], s_range_m: [0, 80], speed_mps: [10, 13]}
  - {class: bicycle, placement: lane, direction: backward, lane: 1, count: [1, 2], s_range_m: [40, 110], speed_mps: [4, 6]}
  - {class: pedestrian, placement: crossing, road: 1, side: both, count: [2, 4], s_range_m: [100, 140], speed_mps: [1.1, 1.6], start_walk_s: [0, 6]}
  - {class: pedestrian, placement: crossing, side: both, count: [1, 3], s_range_m: [20, 40], speed_mps: [1.1, 1.5], start_walk_s: [0, 10]}
  - {class: pedestrian, placement: sidewalk, road: 1, side: both, count: [4, 8], s_range_m: [60, 180], speed_mps: [0.9, 1.5]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [3, 6], s_range_m: [-20, 60], speed_mps: [0, 1.4]}
  - {class: traffic_cone, placement: roadside, road: 1, side: left, count: [3, 5], spacing_m: 3.0, s_range_m: [150, 180]}
clutter:
  roads: [0, 1]
  buildings: {setback_m: [2, 6], length_m: [12, 28], depth_m: [8, 14], height_m: [6, 20], gap_m: [2, 10]}
  pole_spacing_m: [20, 30]
  tree_spacing_m: [12, 20]
  furniture_spacing_m: [8, 18]
