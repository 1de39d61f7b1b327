# Close range: stop-and-go city traffic where most objects are within 15 m of the ego. A slow queue ahead in the
# ego's lane and beside it, cyclists riding alongside, pedestrians crossing just ahead and walking next to the
# kerb, parked trucks, bicycles and motorcycles beside the path, cones at the lane edge. Built to train and check
# the detector on the configurations the geometry-critical bucket is made of (cars 5-12 m ahead, pedestrians a
# few metres beside the path, partly occluded by the parked row), which the other scenes show only now and then.
name: closerange
description: Stop-and-go street with a close queue ahead, cyclists alongside and pedestrians crossing close
duration_s: 20
environment:
  ground: pavement
  sun_elevation_deg: [15, 70]
roads:
  - start: [-100, 0]
    heading_deg: 0
    length_m: 420
    lanes_forward: 2
    lanes_backward: 2
    lane_width_m: 3.2
    parking_strip_m: 2.3
    sidewalk_m: 3.2
    crosswalks_at_m: [112, 128, 150, 172, 198]
ego:
  road: 0
  lane: 0
  start_s_m: [98, 104]
  speed_mps: [2.5, 5.0]
  desired_speed_mps: [5.0, 7.0]
actors:
  # the queue: a slow car (sometimes a truck or a bus) a few metres ahead in the ego's lane, more beside it
  - {class: car, placement: ahead, lane_offset: 0, count: 1, gap_m: [4, 10], speed_mps: [2, 4.5]}
  - {class: car, placement: ahead, lane_offset: 0, count: 1, gap_m: [14, 22], speed_mps: [2, 4.5]}
  - {class: truck, placement: ahead, lane_offset: -1, count: [0, 1], gap_m: [0, 8], speed_mps: [2, 4]}
  - {class: car, placement: ahead, lane_offset: -1, count: [1, 2], gap_m: [-6, 12], speed_mps: [2.5, 5]}
  - {class: bus, placement: ahead, lane_offset: -1, count: [0, 1], gap_m: [14, 25], speed_mps: [2.5, 4]}
  - {class: motorcycle, placement: lane, direction: forward, lane: 1, count: [0, 2], s_range_m: [-15, 15], speed_mps: [4, 7]}
  - {class: bicycle, placement: lane, direction: forward, lane: 0, count: [1, 2], s_range_m: [6, 30], speed_mps: [3, 4.5]}
  # the parked row beside the path, with the odd truck, bicycle and motorcycle between the cars
  - {class: car, placement: parked, side: both, count: [30, 44], s_range_m: [-30, 200]}
  - {class: truck, placement: parked, side: both, count: [2, 4], s_range_m: [-10, 120]}
  - {class: trailer, placement: parked, side: left, count: [0, 2], s_range_m: [0, 150]}
  - {class: bicycle, placement: parked, side: both, count: [3, 6], s_range_m: [-10, 120]}
  - {class: motorcycle, placement: parked, side: both, count: [2, 4], s_range_m: [-10, 120]}
  # oncoming traffic passing close
  - {class: car, placement: lane, direction: backward, count: [6, 10], s_range_m: [0, 250], speed_mps: [4, 8]}
  # pedestrians: crossing just ahead, walking and standing by the kerb
  - {class: pedestrian, placement: crossing, side: both, count: [6, 10], s_range_m: [8, 60], speed_mps: [1.0, 1.8], start_walk_s: [0.0, 12.0]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [20, 32], s_range_m: [-20, 150], speed_mps: [0.8, 1.6]}
  - {class: pedestrian, placement: sidewalk, side: both, count: [6, 12], s_range_m: [-10, 120], speed_mps: 0}
  - {class: bicycle, placement: sidewalk, side: both, count: [1, 3], s_range_m: [-10, 120], speed_mps: [2, 3.5]}
  # a work patch at the lane edge
  - {class: traffic_cone, placement: roadside, side: right, count: [3, 6], spacing_m: [1.5, 3.0], s_range_m: [15, 60]}
  - {class: barrier, placement: roadside, side: left, count: [2, 4], spacing_m: [2.6, 3.0], s_range_m: [20, 90]}
  - {class: construction_vehicle, placement: roadside, side: left, count: [0, 1], s_range_m: [40, 100]}
clutter:
  roads: [0]
  buildings: {setback_m: [0.5, 3], length_m: [10, 26], depth_m: [8, 14], height_m: [6, 22], gap_m: [0, 5]}
  pole_spacing_m: [16, 28]
  tree_spacing_m: [10, 20]
  furniture_spacing_m: [5, 14]
