# Divided highway, 3+3 lanes at 25-30 m/s: the lead vehicle brakes hard, a car cuts in from the right,
# trucks with trailers in the slow lane. Jersey walls and noise walls at the sides.
name: highway
description: Highway at 25-30 m/s with a hard-braking lead vehicle and a cut-in
duration_s: 15
environment:
  ground: grass
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 750
    lanes_forward: 3
    lanes_backward: 3
    lane_width_m: 3.7
    sidewalk_m: 0
ego:
  road: 0
  lane: 1
  start_s_m: [148, 152]
  speed_mps: [26, 28]
  desired_speed_mps: [28, 30]
actors:
  - class: car
    placement: ahead
    lane_offset: 0
    gap_m: [28, 38]
    speed_mps: [26, 28]
    maneuvers:
      - {kind: accel, at_s: [5.5, 7], accel_mps2: [-7.5, -6.5], until_speed_mps: [8, 12]}
      - {kind: accel, at_s: [10, 11], accel_mps2: 2.0, until_speed_mps: 24}
  - class: car
    placement: ahead
    lane_offset: -1
    gap_m: [18, 25]
    speed_mps: [24, 25]
    maneuvers:
      - {kind: lane_change, at_s: [1.5, 2.5], duration_s: [2.5, 3.5], lanes: 1}
  - {class: car, placement: lane, direction: forward, lane: 0, count: [2, 4], s_range_m: [-80, 250], speed_mps: [29, 32]}
  - {class: car, placement: lane, direction: forward, lane: 2, count: [1, 3], s_range_m: [40, 250], speed_mps: [24, 26]}
  - {class: truck, placement: lane, direction: forward, lane: 2, count: [1, 2], s_range_m: [-60, 250], speed_mps: [22, 24]}
  - {class: trailer, placement: lane, direction: forward, lane: 2, count: [1, 2], s_range_m: [-60, 250], speed_mps: [22, 24]}
  - {class: motorcycle, placement: lane, direction: forward, lane: 0, count: [0, 1], s_range_m: [-40, 60], speed_mps: [31, 33]}
  - {class: car, placement: lane, direction: backward, count: [6, 10], s_range_m: [-50, 350], speed_mps: [25, 30]}
  - {class: truck, placement: lane, direction: backward, lane: 2, count: [1, 2], s_range_m: [0, 350], speed_mps: [22, 24]}
  - {class: bus, placement: lane, direction: backward, lane: 2, count: [0, 1], s_range_m: [0, 350], speed_mps: [22, 25]}
clutter:
  roads: [0]
  walls: true
