# Threats at highway speed (26-28 m/s) with a non-reactive ego (a logged drive): the lead brakes hard, a slower
# car cuts in at short gap, a motorcycle filters past along the lane line, a slow truck sits far ahead in the ego's
# lane, at the braking cone's end. Not used in training (the threat suite).
name: threat-highway
description: Highway at 26-28 m/s, non-reactive ego; hard-braking lead, a short-gap cut-in, a motorcycle filtering past, a slow truck far ahead
duration_s: 14
environment:
  ground: grass
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 900
    lanes_forward: 3
    lanes_backward: 3
    lane_width_m: 3.7
    sidewalk_m: 0
ego:
  road: 0
  lane: 1
  start_s_m: [148, 152]
  speed_mps: [26, 28]
  reactive: false
actors:
  - class: car
    placement: ahead
    lane_offset: 0
    gap_m: [34, 40]
    speed_mps: [26, 28]
    reactive: false
    maneuvers:
      - {kind: accel, at_s: [1.2, 1.8], accel_mps2: [-8.0, -7.0], until_speed_mps: [8, 12]}
      - {kind: accel, at_s: [5.0, 5.5], accel_mps2: 3.0, until_speed_mps: 26}
  - class: car
    placement: lane
    direction: forward
    lane: 2
    count: 1
    s_range_m: [150, 155]
    speed_mps: [20, 21]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [20, 24], duration_s: [2.0, 2.4], lanes: 1}
  - class: car
    placement: lane
    direction: forward
    lane: 2
    count: 1
    s_range_m: [250, 256]
    speed_mps: [18, 20]
    reactive: false
    maneuvers:
      - {kind: lane_change, ego_within_m: [20, 24], duration_s: [2.0, 2.4], lanes: 1}
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-60, -50], speed_mps: [36, 38], lateral_m: 1.85, reactive: false}
  - {class: truck, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [300, 310], speed_mps: [8, 10], reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 0, count: [2, 3], s_range_m: [-80, 250], speed_mps: [29, 32]}
  - {class: truck, placement: lane, direction: forward, lane: 2, count: [1, 2], s_range_m: [-60, 120], speed_mps: [22, 24]}
  - {class: car, placement: lane, direction: backward, count: [6, 10], s_range_m: [-50, 450], speed_mps: [25, 30]}
  - {class: truck, placement: lane, direction: backward, lane: 2, count: [1, 2], s_range_m: [0, 450], speed_mps: [22, 24]}
clutter:
  roads: [0]
  walls: true
