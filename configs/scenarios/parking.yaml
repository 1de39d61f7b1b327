# Parking lot: the ego creeps along the aisle between rows of parked cars, pedestrians walking in the aisle and
# standing at the heads of the bays, cones and barriers at the access road.
name: parking
description: Slow ego in a dense parking lot with pedestrians close by
duration_s: 20
environment:
  ground: pavement
roads:
  - start: [-60, 0]
    heading_deg: 0
    length_m: 200
    lanes_forward: 1
    lanes_backward: 1
    lane_width_m: 3.5
    sidewalk_m: 2.5
  - start: [-10, 25]
    heading_deg: 0
    length_m: 80
    lanes_forward: 1
    lanes_backward: 1
    lane_width_m: 3.5
    sidewalk_m: 0
parking_lots:
  - {center: [30, 25], size_m: [80, 26], heading_deg: 0, bay_width_m: 2.6, bay_length_m: 5.2, aisle_m: 7.0}
ego:
  road: 1
  lane: 0
  start_s_m: [3, 8]
  speed_mps: [2.0, 3.0]
  desired_speed_mps: [2.5, 3.5]
actors:
  - {class: car, placement: lot, count: [30, 45]}
  - {class: truck, placement: lot, count: [1, 3]}
  - {class: construction_vehicle, placement: lot, count: [0, 1]}
  - {class: pedestrian, placement: lot, count: [4, 8], speed_mps: [0.7, 1.3]}
  - {class: pedestrian, placement: lot, count: [3, 6], speed_mps: 0}
  - {class: bicycle, placement: lot, count: [1, 3], speed_mps: 0}
  - {class: motorcycle, placement: lot, count: [0, 2], speed_mps: 0}
  - {class: traffic_cone, placement: roadside, road: 0, side: left, count: [4, 7], spacing_m: [1.5, 2.5], s_range_m: [60, 90]}
  - {class: barrier, placement: roadside, road: 0, side: right, count: [3, 5], spacing_m: 2.8, s_range_m: [40, 120]}
  - {class: car, placement: lane, road: 0, direction: any, count: [2, 4], s_range_m: [0, 180], speed_mps: [7, 10]}
  - {class: pedestrian, placement: sidewalk, road: 0, side: both, count: [3, 6], s_range_m: [20, 160], speed_mps: [0.9, 1.5]}
clutter:
  roads: [0, 1]
  buildings: {setback_m: [10, 14], length_m: [15, 35], depth_m: [10, 20], height_m: [5, 14], gap_m: [3, 10]}
  tree_spacing_m: [8, 14]
  furniture_spacing_m: [8, 18]
