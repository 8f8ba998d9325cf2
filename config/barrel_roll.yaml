# Paper, Section IV-B, made to roll safely on the rotor-level IF750A: the
# same vehicle mass and inertia, start, box, ECBF gains and constant
# "barrel roll" command u0 = [19.67 N, 0, -5.13 N m, 0] as
# config/barrel_roll_paper.yaml, but the wrench is made by four rotors in
# [0, 9.75] N whose thrust lags by 30 ms ('+' frame, eq. 3), and every
# command the filter returns is one those rotors can make. Two
# recoverability barriers (docs/barrel_roll.md):
#
# * a body-rate barrier |omega_x|, |omega_y| <= rate_limit_rps;
# * a flip gate: the tilt stays below flip_guard_tilt_deg unless a backup
#   flip the rotors can fly (spin-up at flip_commit_accel_rps2 with the
#   thrust that torque needs, only while the tilt is below 90 deg, then a
#   coast with every rotor at zero) would bring z_B back to
#   flip_exit_tilt_deg on the far side with every z_min, x and y row of
#   free flight still met.
#
# Offline (200 Hz, 20 s): one complete flip, the box never left, every
# command realizable; the gate and the rate barrier cannot always be met
# (relaxed steps, see docs/barrel_roll.md, section 4).
scenario:
  name: barrel_roll
  duration_s: 20.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: rotors          # four rotors: A^-1, lag, clip, A (eq. 3)
  vehicle:
    mass_kg: 1.5
    inertia_kgm2: [0.039, 0.051, 0.102]
    u_min: [0.0, -5.13, -5.13, -0.024]
    u_max: [39.0, 5.13, 5.13, 0.024]
    rotor_positions_m: [[0.5261538461538462, 0.0], [0.0, 0.5261538461538462],
                        [-0.5261538461538462, 0.0], [0.0, -0.5261538461538462]]   # '+', eq. (3)
    rotor_directions: [1, -1, 1, -1]       # sign of each drag torque about z_B
    km_over_kf_m: 0.0012307692307692308  # k_M / k_F
    rotor_thrust_min_n: 0.0
    rotor_thrust_max_n: 9.75
    motor_time_constant_s: 0.03            # first-order rotor thrust lag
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
    input_model: rotors             # every command realizable by the rotors
    disturbance_rate_bound_nps: 0.0 # still air: no changing force to allow for
    weights: [0.2, 1.0, 1.0, 1.0]   # thrust gives way before torque
    rate_limit_rps: 13.0            # body-rate barrier on omega_x, omega_y
    rate_gain: 10.0                 # 1/s
    flip_guard_tilt_deg: 3.0        # brake the tilt before this ...
    flip_exit_tilt_deg: 90.0        # ... unless the budget covers the flip
    flip_commit_rate_rps: 12.0      # backup flip: rate it spins up to
    flip_commit_accel_rps2: 75.0    # backup flip: spin-up (7.6 N of thrust)
    flip_brake_decel_rps2: 60.0     # the brake (needs J_y a / L = 5.8 N)
    flip_gains: [10.0, 10.0]        # alpha of the brake and budget rows, 1/s
  nominal:
    type: constant
    command: [19.67, 0.0, -5.13, 0.0]
