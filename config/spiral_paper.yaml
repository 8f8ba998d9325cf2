# Paper, Section IV-A, as published: a cascaded PD tracker follows a spiral
# that climbs out of the box; the CBF filter must keep the IF750A inside.
# Ideal actuation: thrust and torques are independent inputs in the box of
# Table I, applied as commanded (config/spiral.yaml flies the same on rotors).
scenario:
  name: spiral_paper
  duration_s: 80.0          # s of simulated time
  control_rate_hz: 200.0    # nominal + filter rate (zero-order hold)
  physics_rate_hz: 1000.0   # integration / PyBullet step rate
  actuator: wrench          # the commanded wrench is applied (paper)
  vehicle:                  # IF750A, Table I
    mass_kg: 1.5
    inertia_kgm2: [0.039, 0.051, 0.102]
    u_min: [0.0, -5.13, -5.13, -0.024]   # [f_T N, tau_x, tau_y, tau_z N m]
    u_max: [39.0, 5.13, 5.13, 0.024]
  initial_state:            # xi(0) of the paper: at rest, level, 3 m up
    position_m: [0.0, 0.0, 3.0]
    velocity_mps: [0.0, 0.0, 0.0]
    rpy_rad: [0.0, 0.0, 0.0]
    body_rates_rps: [0.0, 0.0, 0.0]
  filter:
    safe_box:
      min: [-1.0, -1.0, 2.0]  # m, world frame
      max: [1.0, 1.0, 6.0]
    gains:
      p_xy: [1.0, 4.0, 5.0, 5.0]
      p_z: [1.0, 5.0, 10.0, 10.0]
    input_model: box          # the input box of Table I (paper)
    solver: osqp              # the paper reproduction's solver (bit-identical runs)
    disturbance_initial_bound_n: 0.0   # the paper's ideal model: no force to expect
    disturbance_rate_bound_nps: 0.0    # nor one that changes
    weights: [1.0, 1.0, 1.0, 1.0]   # the paper's unweighted norm
  nominal:
    type: pd_tracker
    reference:                # x = a t cos(w t), y = a t sin(w t), z = z0 + c t
      radial_rate_mps: 0.025
      angular_rate_rps: 0.2
      z0_m: 3.0
      climb_rate_mps: 0.06
      yaw_rad: 0.0
