# Training only (seeds 1000+): motorcycles and cars riding close behind and alongside the ego on a 3+3 highway --
# on the lane lines either side, in the next lanes, a little slower or faster than the ego, so most sweeps hold a
# road user 1-25 m behind or beside it, where a roof LiDAR sees only its top and front. The LiDAR-only model (the
# lane's) otherwise sees few of them; never in the threat suite.
name: train-alongside
description: Training only; highway at 22-30 m/s, non-reactive ego; motorcycles and cars close behind and alongside, on the lane lines and in the next lanes
duration_s: 16
environment:
  ground: grass
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 1000
    lanes_forward: 3
    lanes_backward: 2
    lane_width_m: 3.5
    sidewalk_m: 0
ego:
  road: 0
  lane: 1
  start_s_m: [145, 155]
  speed_mps: [22, 30]
  reactive: false
actors:
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-26, -6], speed_mps: [23, 33], lateral_m: [1.5, 2.0], reactive: false}
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-45, -20], speed_mps: [27, 38], lateral_m: [-2.0, -1.5], reactive: false}
  - {class: motorcycle, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [-18, 4], speed_mps: [22, 32], lateral_m: [-0.6, 0.6], reactive: false}
  - {class: motorcycle, placement: lane, direction: forward, lane: 2, count: 1, s_range_m: [-35, -5], speed_mps: [24, 36], lateral_m: [-0.8, 0.8], reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [8, 30], speed_mps: [22, 30], reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 2, count: 1, s_range_m: [-25, 25], speed_mps: [22, 31], reactive: false}
  - {class: car, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [-30, -14], speed_mps: [22, 30], reactive: false}
  - {class: truck, placement: lane, direction: forward, lane: 2, count: [0, 1], s_range_m: [30, 120], speed_mps: [20, 24]}
  - {class: car, placement: lane, direction: forward, lane: 1, count: 1, s_range_m: [30, 60], speed_mps: [22, 30], reactive: false}
  - {class: car, placement: lane, direction: backward, count: [4, 8], s_range_m: [-50, 500], speed_mps: [24, 31]}
clutter:
  roads: [0]
