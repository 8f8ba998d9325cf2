# bench/filter_latency.py (issue 17, item 9): the filter step with a 6-edge
# fence and 4 obstacles on the rotor-level IF750A. A hexagon fence (circum-
# radius 4.5 m, floor 1 m, ceiling 6 m), two pillars and two spheres on
# the waypoint path the PD tracker follows, the last waypoint beyond an edge.
scenario:
  name: fence6_obstacles4
  duration_s: 40.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: rotors
  vehicle:
    motor_time_constant_s: 0.03
    radius_m: 0.5
  initial_state:
    position_m: [-2.3, -0.2, 3.0]
  filter:
    geofence:
      polygon_xy_m: [4.5, 0.0, 2.25, 3.897, -2.25, 3.897, -4.5, 0.0, -2.25, -3.897, 2.25, -3.897]
      z_min_m: 1.0
      z_max_m: 6.0
    obstacles:
      spheres_m: [1.5, 1.5, 3.0, 0.5, -1.0, 2.0, 3.5, 0.4]
      cylinders_m: [0.0, -1.1, 0.4, 2.5, -0.5, 0.3]
  nominal:
    type: pd_tracker
    path:
      waypoints_m: [-2.3, -0.2, 3.0, -1.5, -1.3, 3.0, 3.0, -0.6, 3.0, 1.4, 1.6, 3.0, -1.2, 2.1, 3.4, -6.0, 1.0, 3.0]
      speed_mps: 1.0
