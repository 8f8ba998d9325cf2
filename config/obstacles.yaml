# Issue 17: a fence beyond the box. The rotor-level IF750A (as
# config/spiral.yaml) follows a waypoint path with the cascaded PD tracker
# through a pentagon fence (floor 1 m, ceiling 5.5 m) with a pillar and a
# sphere in its way, and a last waypoint outside the fence. The filter keeps
# a ball of the vehicle's radius (0.5 m: arms and propellers) inside the
# prism and clear of both obstacles; every command is one the rotors make.
scenario:
  name: obstacles
  duration_s: 30.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: rotors
  vehicle:
    motor_time_constant_s: 0.03
    radius_m: 0.5
  initial_state:
    position_m: [-2.5, -1.5, 3.0]
    velocity_mps: [0.0, 0.0, 0.0]
    rpy_rad: [0.0, 0.0, 0.0]
    body_rates_rps: [0.0, 0.0, 0.0]
  filter:
    geofence:
      polygon_xy_m: [-5.0, -4.5, 4.5, -5.0, 6.0, 1.0, 1.0, 6.0, -5.5, 3.0]
      z_min_m: 1.0
      z_max_m: 5.5
    obstacles:
      spheres_m: [2.5, 1.5, 2.6, 0.6]     # cx, cy, cz, r
      cylinders_m: [0.0, -1.05, 0.4]      # a pillar: cx, cy, r
  nominal:
    type: pd_tracker
    path:
      # through the pillar, through the sphere, then out through an edge
      waypoints_m: [-2.5, -1.5, 3.0, 3.0, -0.5, 2.6, 2.0, 3.0, 2.6, -6.0, 5.0, 3.0]
      speed_mps: 1.0
