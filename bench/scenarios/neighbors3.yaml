# bench/filter_latency.py (issue 18, item 6): the filter step with three
# neighbours on the rotor-level IF750A. Four vehicles start at the corners
# of a 6 m square at 3 m and fly to (near) the opposite corners at 1 m/s,
# all through the centre (the goals a little off the diagonals and heights
# so that the four do not lock in a symmetric standstill), each filter keeping D = 1 m from the three others
# (share 0.5, all filter); vehicle_0 is timed, its neighbours' states the
# fleet run's at the same ticks.
scenario:
  name: neighbors3
  duration_s: 20.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: rotors
  vehicle:
    motor_time_constant_s: 0.03
    radius_m: 0.5
  filter:
    geofence:
      polygon_xy_m: [-5.0, -5.0, 5.0, -5.0, 5.0, 5.0, -5.0, 5.0]
      z_min_m: 1.0
      z_max_m: 5.0
    neighbors:
      separation_m: 1.0
  vehicles:
    - name: vehicle_0
      initial_state: {position_m: [-3.0, -3.0, 3.0]}
      nominal: {type: pd_tracker, path: {waypoints_m: [-3.0, -3.0, 3.0, 3.0, 2.6, 3.0], speed_mps: 1.0}}
    - name: vehicle_1
      initial_state: {position_m: [3.0, -3.0, 3.0]}
      nominal: {type: pd_tracker, path: {waypoints_m: [3.0, -3.0, 3.0, -2.6, 3.0, 3.3], speed_mps: 1.0}}
    - name: vehicle_2
      initial_state: {position_m: [3.0, 3.0, 3.0]}
      nominal: {type: pd_tracker, path: {waypoints_m: [3.0, 3.0, 3.0, -3.0, -2.6, 2.7], speed_mps: 1.0}}
    - name: vehicle_3
      initial_state: {position_m: [-3.0, 3.0, 3.0]}
      nominal: {type: pd_tracker, path: {waypoints_m: [-3.0, 3.0, 3.0, 2.6, -3.0, 3.0], speed_mps: 1.0}}
