# Paper, Section IV-B, made to roll safely: the same vehicle, start, box,
# ECBF gains, unweighted QP and constant "barrel roll" command
# u0 = [19.67 N, 0, -5.13 N m, 0] as config/barrel_roll_paper.yaml, plus
# two recoverability barriers (docs/barrel_roll.md):
#
# * a body-rate barrier |omega_x|, |omega_y| <= rate_limit_rps;
# * a flip gate: the tilt stays below flip_guard_tilt_deg unless a flip
#   with the thrust off (spun up at flip_commit_accel_rps2 to
#   flip_commit_rate_rps) would bring z_B back to flip_exit_tilt_deg on the
#   far side with every z_min, x and y row of the box still met.
#
# Offline (200 Hz, 20 s): 10 complete rolls, no step relaxed, the box
# never left.
scenario:
  name: barrel_roll
  duration_s: 20.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  vehicle:
    mass_kg: 1.5
    inertia_kgm2: [0.039, 0.051, 0.102]
    u_min: [0.0, -5.13, -5.13, -0.024]
    u_max: [39.0, 5.13, 5.13, 0.024]
  initial_state:            # at rest, level, 9 m up
    position_m: [0.0, 0.0, 9.0]
    velocity_mps: [0.0, 0.0, 0.0]
    rpy_rad: [0.0, 0.0, 0.0]
    body_rates_rps: [0.0, 0.0, 0.0]
  filter:
    safe_box:
      min: [-4.0, -4.0, 2.0]
      max: [4.0, 4.0, 13.0]
    gains:
      p_xy: [1.0, 4.0, 5.0, 5.0]
      p_z: [1.0, 5.0, 10.0, 10.0]
    weights: [1.0, 1.0, 1.0, 1.0]   # the paper's unweighted norm
    rate_limit_rps: 14.0            # body-rate barrier on omega_x, omega_y
    rate_gain: 10.0                 # 1/s
    flip_guard_tilt_deg: 3.0        # brake the tilt before this ...
    flip_exit_tilt_deg: 110.0       # ... unless the budget covers the flip
    flip_commit_rate_rps: 13.0      # backup flip: held body rate
    flip_commit_accel_rps2: 90.0    # backup flip: spin-up (tau_y,max/J_y = 100.6)
    flip_brake_decel_rps2: 60.0     # the brake's deceleration
    flip_gains: [10.0, 10.0]        # alpha of the brake and budget rows, 1/s
  nominal:
    type: constant
    command: [19.67, 0.0, -5.13, 0.0]
