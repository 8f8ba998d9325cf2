# Issue 17: takeoff and landing. The rotor-level IF750A stands on the
# ground (its centre at 0.2 m) below the fence's floor (1.5 m). The floor
# is enforced once the vehicle has climbed into the fence (ArduPilot's
# FENCE_AUTOENABLE); the PD tracker flies a path whose first leg asks for
# more height than the ceiling (4 m) allows; at 20 s the filter is told to
# land (the floor goes to the ground with at most 0.5 m/s of descent there)
# while the tracker asks to descend fast, below the ground.
scenario:
  name: takeoff_land
  duration_s: 34.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: rotors
  vehicle:
    motor_time_constant_s: 0.03
    radius_m: 0.5
  plant:
    ground_z_m: 0.2
  land_at_s: 20.0
  initial_state:
    position_m: [0.0, 0.0, 0.2]
    velocity_mps: [0.0, 0.0, 0.0]
    rpy_rad: [0.0, 0.0, 0.0]
    body_rates_rps: [0.0, 0.0, 0.0]
  filter:
    geofence:
      polygon_xy_m: [-3.0, -3.0, 3.0, -3.0, 3.0, 3.0, -3.0, 3.0]
      z_min_m: 1.5
      z_max_m: 4.0
      ground_z_m: 0.2
      touchdown_speed_mps: 0.5
  nominal:
    type: pd_tracker
    path:
      waypoints_m: [0.0, 0.0, 0.2, 0.0, 0.0, 5.0, 2.0, 1.0, 3.0, 1.0, 1.0, 3.0, 1.0, 1.0, -3.0]
      speed_mps: 1.0
