# A short run for the replay regression test: the tracker climbs at 1 m/s
# toward the ceiling, so the filter passes its commands through at first
# and regulates the thrust from about 1 s on (box of the paper's spiral).
scenario:
  name: replay
  duration_s: 2.5
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  initial_state:
    position_m: [0.1, -0.1, 4.0]
    velocity_mps: [0.0, 0.0, 0.0]
    rpy_rad: [0.0, 0.0, 0.0]
    body_rates_rps: [0.0, 0.0, 0.0]
  filter:
    safe_box: {min: [-1.0, -1.0, 2.0], max: [1.0, 1.0, 6.0]}
    gains: {p_xy: [1.0, 4.0, 5.0, 5.0], p_z: [1.0, 5.0, 10.0, 10.0]}
    # no force to expect at the start: without the observer's start-up
    # bound the filter passes the climb through until the ceiling is near
    disturbance_initial_bound_n: 0.0
    disturbance_rate_bound_nps: 0.0
  nominal:
    type: pd_tracker
    reference: {radial_rate_mps: 0.1, angular_rate_rps: 0.5, z0_m: 4.0,
                climb_rate_mps: 1.0, yaw_rad: 0.0}
