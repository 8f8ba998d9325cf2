# Paper, Section IV-B, as published: a constant "barrel roll" command
# u0 = [19.67 N, 0, -5.13 N m, 0] with the unweighted QP. With these
# settings the filter cancels the torque and the vehicle does not roll
# (see README, "The barrel roll").
scenario:
  name: barrel_roll_paper
  duration_s: 20.0
  control_rate_hz: 200.0
  physics_rate_hz: 1000.0
  actuator: wrench          # ideal actuation: the commanded wrench (paper)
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
    input_model: box          # the input box of Table I (paper)
    solver: osqp              # the paper reproduction's solver (bit-identical runs)
    disturbance_initial_bound_n: 0.0   # the paper's ideal model: no force to expect
    disturbance_rate_bound_nps: 0.0    # nor one that changes
    weights: [1.0, 1.0, 1.0, 1.0]
  nominal:
    type: constant
    command: [19.67, 0.0, -5.13, 0.0]
