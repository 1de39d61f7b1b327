# Vulnerable road users and conflicts at city speed: pedestrians step onto the zebras as the ego approaches, a
# slower car cuts in close ahead, a cyclist rides in the ego's lane. Built to put safety-critical objects (short
# time-to-collision, DESIGN section 1) in front of the detector, which the other scenes rarely do.
name: crossing
description: City street at 11-13 m/s with pedestrians stepping out, a close cut-in and a cyclist in lane
duration_s: 16
environment:
  ground: pavement
  sun_elevation_deg: [20, 60]
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 600
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.3
    parking_strip_m: 2.4
    sidewalk_m: 3.5
    crosswalks_at_m: [205, 265, 330]
ego:
  road: 0
  lane: 0
  start_s_m: [148, 152]
  speed_mps: [11, 13]
  desired_speed_mps: [12, 13]
actors:
  - {class: car, placement: parked, side: both, count: [30, 44], s_range_m: [-40, 380]}
  - {class: truck, placement: parked, side: right, count: [1, 3], s_range_m: [20, 300]}
  - {class: car, placement: lane, direction: backward, count: [8, 14], s_range_m: [-30, 420], speed_mps: [8, 12]}
  - {class: bus, placement: lane, direction: backward, lane: 1, count: 1, s_range_m: [60, 300], speed_mps: [8, 9]}
  # the cut-in: a slower car one lane over, just ahead, moves into the ego's lane
  - class: car
    placement: ahead
    lane_offset: -1
    gap_m: [5, 9]
    speed_mps: [8, 9]
    maneuvers:
      - {kind: lane_change, at_s: [0.8, 1.5], duration_s: [1.8, 2.4], lanes: 1}
  # a cyclist in the ego's lane further on
  - {class: bicycle, placement: lane, direction: forward, lane: 0, count: 1, s_range_m: [110, 130], speed_mps: [4, 5]}
  # pedestrians stepping onto the zebras (s 205 / 265 / 330 m, the ego starts near 150 m) as the ego comes
  - {class: pedestrian, placement: crossing, side: both, count: [3, 5], s_range_m: [50, 60], speed_mps: [1.4, 2.0], start_walk_s: [2.0, 4.5]}
  - {class: pedestrian, placement: crossing, side: both, count: [2, 4], s_range_m: [110, 120], speed_mps: [1.4, 2.0], start_walk_s: [6.0, 9.0]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [16, 26], s_range_m: [-30, 400], speed_mps: [0.9, 1.6]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [4, 8], s_range_m: [-10, 400], speed_mps: 0}
  - {class: bicycle, placement: parked, side: both, count: [1, 3], s_range_m: [-10, 380]}
  - {class: traffic_cone, placement: roadside, side: left, count: [3, 5], spacing_m: [2.5, 3.5], s_range_m: [240, 260]}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 4], length_m: [12, 30], depth_m: [8, 16], height_m: [7, 26], gap_m: [0, 6]}
  pole_spacing_m: [18, 30]
  tree_spacing_m: [10, 22]
  furniture_spacing_m: [5, 14]
