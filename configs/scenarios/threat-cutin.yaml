# Threats on an arterial road at 14-15 m/s with a non-reactive ego (a logged drive): the lead car brakes hard, a
# slower car cuts in at short gap, motorcycles filter along the lane line (one overtaking from behind, one slower
# ahead). Not used in training (the threat suite).
name: threat-cutin
description: Arterial at 14-15 m/s, non-reactive ego; hard-braking lead, a short-gap cut-in, motorcycles filtering between lanes
duration_s: 14
environment:
  ground: pavement
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 600
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.4
    sidewalk_m: 3.0
ego:
  road: 0
  lane: 0
  start_s_m: [148, 152]
  speed_mps: [14, 15]
  reactive: false
actors:
  # the lead brakes hard to walking pace, then drives on
  - class: car
    placement: ahead
    lane_offset: 0
    gap_m: [24, 30]
    speed_mps: [14, 15]
    reactive: false
    maneuvers:
      - {kind: accel, at_s: [1.2, 1.8], accel_mps2: [-7.5, -6.5], until_speed_mps: [1, 3]}
      - {kind: accel, at_s: [4.5, 5.0], accel_mps2: 3.0, until_speed_mps: 14}
  # a slower car in the kerb lane cuts in as the ego comes up beside it
  - class: car
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [95, 100]
    speed_mps: [9, 10]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [15, 19], duration_s: [1.8, 2.2], lanes: 1}
  - class: car
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [150, 156]
    speed_mps: [8, 9]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [13, 17], duration_s: [1.6, 2.0], lanes: 1}
  # a motorcycle overtaking along the lane line from behind, and a slower one filtering ahead
  - {class: motorcycle, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [-45, -38], speed_mps: [22, 24], lateral_m: -1.7, reactive: false}
  - {class: motorcycle, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [175, 185], speed_mps: [5, 6], lateral_m: -1.7, reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 1, count: [2, 4], s_range_m: [-60, 40], speed_mps: [11, 13]}
  - {class: truck, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [210, 260], speed_mps: [9, 10]}
  - {class: car, placement: lane, direction: backward, count: [8, 12], s_range_m: [-50, 400], speed_mps: [12, 15]}
  - {class: bus, placement: lane, direction: backward, lane: 1, count: 1, s_range_m: [50, 300], speed_mps: [10, 12]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [8, 14], s_range_m: [-20, 260], speed_mps: [0.9, 1.5]}
clutter:
  roads: [0]
  buildings: {setback_m: [1, 6], length_m: [12, 30], depth_m: [8, 16], height_m: [7, 24], gap_m: [0, 8]}
  pole_spacing_m: [20, 32]
  tree_spacing_m: [12, 24]
