# Issue 18: two vehicles in one fence. Both are the rotor-level IF750A (as
# config/obstacles.yaml: four rotors in [0, 9.75] N with a 30 ms lag, a
# 0.5 m radius), each with its own cbf_filter and PD tracker (namespaces
# /quad1 and /quad2 through the ROS graph), in a square fence (floor 1 m,
# ceiling 5 m). Their paths would collide: first head-on along x (0.2 m
# apart sideways, at 1 m/s each: they meet at x = 0 at 3 s), then crossing
# at right angles at (0, -2.5) at 11.4 s (quad1 along -x, quad2 along -y;
# quad2 then turns east, past quad1 again).
# Each filter keeps the centres at least neighbors.separation_m apart
# (share 0.5: each vehicle does half, both run the filter).
scenario:
  name: two_vehicles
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
      separation_m: 1.0       # D, centre to centre (covers both radii)
      timeout_s: 0.5
      share: 0.5
  vehicles:
    - name: quad1
      initial_state:
        position_m: [-3.0, -0.1, 3.0]
      nominal:
        type: pd_tracker
        path:
          # head-on to x = 3, then the crossing leg along -x through (0, -2.5)
          waypoints_m: [-3.0, -0.1, 3.0, 3.0, -0.1, 3.0, 3.0, -2.5, 3.0, -3.0, -2.5, 3.0]
          speed_mps: 1.0
    - name: quad2
      initial_state:
        position_m: [3.0, 0.1, 3.0]
      nominal:
        type: pd_tracker
        path:
          # head-on to x = -3, back to x = 0 and the crossing leg along -y,
          # timed to reach (0, -2.5) with quad1 (the same path length, 11.4 m)
          waypoints_m: [3.0, 0.1, 3.0, -3.0, 0.1, 3.0, 0.0, -0.10714, 3.0, 0.0, -3.8, 3.0, 3.5, -3.8, 3.0]
          speed_mps: 1.0
