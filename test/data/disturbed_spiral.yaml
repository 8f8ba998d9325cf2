# The rotor-level spiral (config/spiral.yaml) on a vehicle the filter's model
# does not know: 15 % heavier than modelled, in a steady 2 N wind. For the
# tests: offline and through the ROS graph it must stay inside.
scenario:
  name: disturbed_spiral
  duration_s: 60.0          # s of simulated time (the ceiling from about 50 s)
  control_rate_hz: 200.0    # nominal + filter rate (zero-order hold)
  physics_rate_hz: 1000.0   # integration / PyBullet step rate
  actuator: rotors          # four rotors: A^-1, lag, clip, A (eq. 3)
  plant:                    # what the filter's model does not know
    mass_scale: 1.15        # the vehicle is 15 % heavier (inertia too)
    external_force_n: [2.0, 0.0, 0.0]   # a steady 2 N wind toward +x
  vehicle:                  # IF750A, Table I
    mass_kg: 1.5
    inertia_kgm2: [0.039, 0.051, 0.102]
    u_min: [0.0, -5.13, -5.13, -0.024]   # [f_T N, tau_x, tau_y, tau_z N m]
    u_max: [39.0, 5.13, 5.13, 0.024]
    rotor_positions_m: [[0.5261538461538462, 0.0], [0.0, 0.5261538461538462],
                        [-0.5261538461538462, 0.0], [0.0, -0.5261538461538462]]   # '+', eq. (3)
    rotor_directions: [1, -1, 1, -1]       # sign of each drag torque about z_B
    km_over_kf_m: 0.0012307692307692308  # k_M / k_F
    rotor_thrust_min_n: 0.0
    rotor_thrust_max_n: 9.75
    motor_time_constant_s: 0.03            # first-order rotor thrust lag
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
    input_model: rotors       # every command realizable by the rotors
    weights: [1.0, 1.0, 1.0, 1.0]   # the paper's unweighted norm
  nominal:
    type: pd_tracker
    reference:                # x = a t cos(w t), y = a t sin(w t), z = z0 + c t
      radial_rate_mps: 0.025
      angular_rate_rps: 0.2
      z0_m: 3.0
      climb_rate_mps: 0.06
      yaw_rad: 0.0
