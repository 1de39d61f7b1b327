# Urban street: 2+2 lanes with kerb-side parking, zebra crossings, shops; parked cars, a work zone,
# crossing pedestrians, cyclists, oncoming traffic and buses, long enough for a 60 s drive (the default run is
# 30 s). Ranges [lo, hi] are sampled per seed; s ranges are metres along the road from the ego's start.
name: urban
description: City street with parked cars, crossing pedestrians, cyclists and a work zone
duration_s: 30
environment:
  ground: pavement
  sun_elevation_deg: [15, 65]
roads:
  - start: [-150, 0]
    heading_deg: 0
    length_m: 960
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.3
    parking_strip_m: 2.4
    sidewalk_m: 3.5
    crosswalks_at_m: [178, 236, 300, 390, 470, 560, 650, 730]
ego:
  road: 0
  lane: 0
  start_s_m: [145, 155]
  speed_mps: [6, 9]
  desired_speed_mps: [9, 11]
actors:
  # Work zone first, so parked cars keep clear of it.
  - {class: construction_vehicle, placement: roadside, side: right, count: 1, s_range_m: [55, 75]}
  - {class: construction_vehicle, placement: roadside, side: left, count: 1, s_range_m: [355, 375]}
  - {class: traffic_cone, placement: roadside, side: right, count: [4, 8], spacing_m: [2.5, 3.5], s_range_m: [40, 50]}
  - {class: traffic_cone, placement: roadside, side: left, count: [3, 6], spacing_m: [2.5, 3.5], s_range_m: [330, 350]}
  - {class: barrier, placement: roadside, side: left, count: [2, 4], spacing_m: [2.7, 3.0], s_range_m: [20, 90]}
  - {class: barrier, placement: roadside, side: right, count: [3, 5], spacing_m: [2.7, 3.0], s_range_m: [420, 520]}
  - {class: car, placement: parked, side: both, count: [56, 80], s_range_m: [-40, 700]}
  - {class: truck, placement: parked, side: both, count: [3, 6], s_range_m: [-20, 680]}
  - {class: trailer, placement: parked, side: left, count: [2, 3], s_range_m: [30, 650]}
  - {class: bicycle, placement: parked, side: both, count: [2, 6], s_range_m: [-10, 650]}
  - {class: car, placement: lane, direction: backward, count: [18, 28], s_range_m: [-30, 900], speed_mps: [7, 11]}
  - {class: bus, placement: lane, direction: backward, lane: 1, count: [2, 3], s_range_m: [40, 800], speed_mps: [7, 9]}
  - {class: car, placement: ahead, lane_offset: 0, count: 1, gap_m: [12, 25], speed_mps: [7, 9]}
  - {class: car, placement: lane, direction: forward, lane: 1, count: [3, 6], s_range_m: [-30, 300], speed_mps: [7, 10]}
  - {class: truck, placement: lane, direction: forward, lane: 1, count: [1, 2], s_range_m: [30, 400], speed_mps: [6, 8]}
  - {class: bicycle, placement: lane, direction: forward, lane: 1, count: [3, 7], s_range_m: [-10, 500], speed_mps: [3.5, 6]}
  - {class: motorcycle, placement: lane, direction: any, count: [3, 5], s_range_m: [-20, 600], speed_mps: [9, 12]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [30, 48], s_range_m: [-30, 680], speed_mps: [0.9, 1.6]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [8, 16], s_range_m: [-10, 680], speed_mps: 0}
  - {class: pedestrian, placement: crossing, side: both, count: [8, 14], s_range_m: [20, 600], speed_mps: [1.1, 1.6], start_walk_s: [0, 50]}
  - {class: bicycle, placement: sidewalk, side: both, count: [1, 3], s_range_m: [0, 650], speed_mps: [2.5, 4]}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 4], length_m: [12, 30], depth_m: [8, 16], height_m: [7, 26], gap_m: [0, 6]}
  pole_spacing_m: [18, 30]
  tree_spacing_m: [10, 22]
  furniture_spacing_m: [5, 14]
