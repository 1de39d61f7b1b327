# Training only (seeds 1000+): city threats laid out unlike the threat suite's -- a wider 2+2 street at 7-13 m/s,
# pedestrians stepping out between parked cars and vans at 16-44 m, slower and faster, from both kerbs; oncoming cars
# turning across at varied distances; cyclists and a motorcycle overtaken or overtaking. Gives the LiDAR-only model
# (the lane's) partly hidden pedestrians and turning cars; never in the threat suite.
name: train-threats-city
description: Training only; city street at 7-13 m/s, non-reactive ego; pedestrians stepping out between parked vehicles, oncoming cars turning across, cyclists and a motorcycle
duration_s: 16
environment:
  ground: pavement
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 600
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.5
    parking_strip_m: 2.2
    sidewalk_m: 3.0
ego:
  road: 0
  lane: 0
  start_s_m: [140, 160]
  speed_mps: [7, 13]
  reactive: false
actors:
  - {class: truck, placement: parked, side: right, count: 1, s_range_m: [70, 74]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [78, 80], speed_mps: [1.2, 2.0], start_walk_ego_m: [22, 30]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 2, s_range_m: [30, 60], speed_mps: [1.6, 2.8], start_walk_ego_m: [18, 44]}
  - {class: pedestrian, placement: crossing, side: left, mid_block: true, count: 2, s_range_m: [95, 140], speed_mps: [1.4, 2.6], start_walk_ego_m: [20, 40]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [150, 175], speed_mps: [1.0, 2.4], start_walk_ego_m: [16, 36]}
  - class: car
    placement: lane
    direction: backward
    lane: 0
    count: 1
    s_range_m: [100, 130]
    speed_mps: [6, 10]
    reactive: false
    maneuvers:
      - {kind: turn, ego_within_m: [28, 52], angle_deg: 90, arc_m: [12, 19]}
  - class: car
    placement: lane
    direction: backward
    lane: 0
    count: 1
    s_range_m: [200, 240]
    speed_mps: [6, 10]
    reactive: false
    maneuvers:
      - {kind: turn, ego_within_m: [28, 52], angle_deg: 90, arc_m: [12, 19]}
  - class: bicycle
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [60, 90]
    speed_mps: [3.5, 6.0]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [10, 22], duration_s: [1.2, 2.2], lanes: 1}
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-40, -20], speed_mps: [14, 18], lateral_m: [-1.9, -1.5], reactive: false}
  - {class: car, placement: parked, side: both, count: [24, 34], s_range_m: [-40, 240]}
  - {class: car, placement: lane, direction: backward, lane: 1, count: [3, 6], s_range_m: [0, 350], speed_mps: [8, 12]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [8, 14], s_range_m: [-20, 240], speed_mps: [0.8, 1.5]}
  - {class: bicycle, placement: parked, side: both, count: [1, 3], s_range_m: [-10, 220]}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 5], length_m: [10, 28], depth_m: [8, 16], height_m: [6, 22], gap_m: [0, 8]}
  pole_spacing_m: [16, 28]
  tree_spacing_m: [9, 20]
  furniture_spacing_m: [6, 14]
