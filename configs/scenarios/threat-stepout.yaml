# Threats at city speed, the way logged drives hold them: the ego keeps its speed (a recorded ego never reacts to
# what our perception sees) while children step out between parked cars, a pedestrian crosses from behind a
# parked bus and a cyclist swerves out of the kerb lane into the ego's. Not used in training (the threat suite).
name: threat-stepout
description: City street at 10-11 m/s, non-reactive ego; children stepping out between parked cars, a pedestrian from behind a bus, a cyclist swerving in
duration_s: 14
environment:
  ground: pavement
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 500
    lanes_forward: 2
    lanes_backward: 1
    lane_width_m: 3.3
    parking_strip_m: 2.4
    sidewalk_m: 3.5
ego:
  road: 0
  lane: 0
  start_s_m: [148, 152]
  speed_mps: [10, 11]
  reactive: false
actors:
  # the bus first, so the parked cars leave its place free; the pedestrian steps out just in front of it
  - {class: bus, placement: parked, side: right, count: 1, s_range_m: [58, 60]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [66, 68], speed_mps: [1.8, 2.2], start_walk_ego_m: [30, 34]}
  # children running out between the parked cars, one after another as the ego comes
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [38, 42], speed_mps: [2.2, 2.6], start_walk_ego_m: [30, 36]}
  - {class: pedestrian, placement: crossing, side: left, mid_block: true, count: 1, s_range_m: [86, 92], speed_mps: [2.0, 2.4], start_walk_ego_m: [30, 36]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [104, 110], speed_mps: [2.2, 2.6], start_walk_ego_m: [30, 36]}
  - {class: pedestrian, placement: crossing, side: left, mid_block: true, count: 1, s_range_m: [120, 126], speed_mps: [2.0, 2.4], start_walk_ego_m: [30, 36]}
  - {class: pedestrian, placement: crossing, side: right, mid_block: true, count: 1, s_range_m: [136, 142], speed_mps: [2.2, 2.6], start_walk_ego_m: [30, 36]}
  # the cyclist in the kerb lane, overtaken, swerves into the ego's lane
  - class: bicycle
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [44, 46]
    speed_mps: [4.5, 5.0]
    reactive: false
    maneuvers:
      - {kind: lane_change, at_s: [4.8, 5.2], duration_s: [1.4, 1.8], lanes: 1}
  - {class: car, placement: parked, side: both, count: [26, 34], s_range_m: [-30, 220]}
  - {class: car, placement: lane, direction: backward, count: [4, 7], s_range_m: [0, 300], speed_mps: [8, 11]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [10, 16], s_range_m: [-20, 220], speed_mps: [0.9, 1.5]}
  - {class: bicycle, placement: parked, side: both, count: [1, 2], s_range_m: [-10, 200]}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 4], length_m: [12, 30], depth_m: [8, 16], height_m: [7, 24], gap_m: [0, 6]}
  pole_spacing_m: [18, 30]
  tree_spacing_m: [10, 22]
  furniture_spacing_m: [6, 14]
