# Training only (seeds 1000+): highway threats laid out unlike the threat suite's -- a 2+2 road at 22-32 m/s,
# motorcycles closing from behind along either lane line, slow trucks and cars 45-80 m ahead at the braking cone's
# far end, cut-ins from both sides and a braking lead. Gives the LiDAR-only model far, sparse vehicles and
# motorcycles seen from behind; never in the threat suite.
name: train-threats-highway
description: Training only; highway at 22-32 m/s, non-reactive ego; motorcycles from behind on the lane lines, slow vehicles far ahead, cut-ins, a braking lead
duration_s: 16
environment:
  ground: grass
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 1000
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.6
    sidewalk_m: 0
ego:
  road: 0
  lane: 0
  start_s_m: [145, 155]
  speed_mps: [22, 32]
  reactive: false
actors:
  - class: car
    placement: ahead
    lane_offset: 0
    gap_m: [26, 50]
    speed_mps: [22, 30]
    reactive: false
    maneuvers:
      - {kind: accel, at_s: [2.0, 6.0], accel_mps2: [-8.0, -5.0], until_speed_mps: [6, 14]}
  - class: car
    placement: lane
    direction: forward
    lane: 1
    count: 1
    s_range_m: [160, 200]
    speed_mps: [15, 22]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [14, 30], duration_s: [1.6, 2.6], lanes: -1}
  - {class: motorcycle, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [-50, -30], speed_mps: [32, 42], lateral_m: [1.5, 1.9], reactive: false}
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-70, -40], speed_mps: [32, 42], lateral_m: [-1.9, -1.5], reactive: false}
  - {class: truck, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [330, 420], speed_mps: [6, 12], reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [260, 320], speed_mps: [8, 14], reactive: false}
  - {class: truck, placement: lane, direction: forward, lane: 1, count: [1, 2], s_range_m: [-40, 140], speed_mps: [20, 24]}
  - {class: car, placement: lane, direction: forward, lane: 1, count: [1, 3], s_range_m: [-80, 260], speed_mps: [26, 33]}
  - {class: car, placement: lane, direction: backward, count: [5, 9], s_range_m: [-50, 500], speed_mps: [24, 31]}
  - {class: truck, placement: lane, direction: backward, count: [1, 2], s_range_m: [0, 500], speed_mps: [20, 24]}
clutter:
  roads: [0]
