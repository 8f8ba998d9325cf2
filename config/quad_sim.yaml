# Parameters of the quad_sim node (PyBullet, IF750A).
# Run: ros2 run quad_cbf_ros quad_sim --ros-args --params-file config/quad_sim.yaml
# Topics: wrench_safe in; odom, /clock out.
# Keyed '/**': any node name, any namespace (-r __ns:=/quad1 too);
# a key 'quad_sim' would match /quad_sim only.
/**:
  ros__parameters:
    # Vehicle mass, kg (> 0).
    vehicle.mass: 1.5
    # Diagonal of the body inertia, kg m^2 (> 0).
    vehicle.inertia: [0.039, 0.051, 0.102]
    # Input lower bounds [f_T N, tau_x, tau_y, tau_z N m].
    limits.u_min: [0.0, -5.13, -5.13, -0.024]
    # Input upper bounds [f_T N, tau_x, tau_y, tau_z N m].
    limits.u_max: [39.0, 5.13, 5.13, 0.024]
    # Rotor positions in the body x-y plane, m: [x1, y1, x2, y2, x3, y3, x4, y4] (default: the '+' frame of eq. (3)).
    vehicle.rotor_positions_m: [0.5261538461538462, 0.0, 0.0, 0.5261538461538462, -0.5261538461538462, 0.0, 0.0, -0.5261538461538462]
    # Sign of each rotor's drag torque about body z, +1 or -1.
    vehicle.rotor_directions: [1, -1, 1, -1]
    # Rotor drag torque per newton of thrust k_M/k_F, m (> 0).
    vehicle.km_over_kf_m: 0.0012307692307692308
    # Smallest thrust of one rotor, N (>= 0).
    limits.rotor_thrust_min_n: 0.0
    # Largest thrust of one rotor, N.
    limits.rotor_thrust_max_n: 9.75
    # First-order lag of each rotor's thrust, s (>= 0; 0: instantaneous).
    vehicle.motor_time_constant_s: 0.0
    # 'rotors': the command goes through the four rotors (allocation inverse, lag, thrust range), each force at its arm; 'wrench': the command, clipped to limits.u_min/u_max, at the centre of mass (the paper).
    actuator: 'rotors'
    # A constant force on the vehicle (wind), world frame, N [x, y, z].
    external_force_n: [0.0, 0.0, 0.0]
    # One vehicle per name, on the topics <name>/odom and <name>/wrench_safe ('': odom and wrench_safe), each stepped with the same /clock.
    bodies: ['']
    # Initial position, m, world (3 values per body).
    initial_state.position_m: [0.0, 0.0, 3.0]
    # Initial velocity, m/s, world (3 per body).
    initial_state.velocity_mps: [0.0, 0.0, 0.0]
    # Initial Z-Y-X roll, pitch, yaw, rad (3 per body).
    initial_state.rpy_rad: [0.0, 0.0, 0.0]
    # Initial body rates, rad/s (3 per body).
    initial_state.body_rates_rps: [0.0, 0.0, 0.0]
    # Physics step rate, Hz (a multiple of control_rate_hz).
    physics_rate_hz: 1000.0
    # Odometry / control rate, Hz.
    control_rate_hz: 200.0
    # Wait for the command of each tick before stepping.
    lockstep: true
    # Wall time to wait for a tick's command, s.
    lockstep_timeout_s: 2.0
    # Free-running speed relative to real time.
    real_time_factor: 1.0
    # Stop after this much simulated time, s (0: never).
    duration_s: 0.0
    # Wait until odom has this many subscribers.
    start_after_subscribers: 0
    # Give up waiting for subscribers after this, s.
    startup_timeout_s: 30.0
    # Command held until the first arrives.
    initial_command: [0.0, 0.0, 0.0, 0.0]
    # Odometry header.frame_id.
    world_frame: 'world'
    # Odometry child_frame_id.
    body_frame: 'base_link'
    # true: flat ground at ground_z_m (the offline contact: a centre below it is put on it at rest after each control step).
    ground_contact: false
    # Height of the vehicle's centre standing on the ground, m (with ground_contact; the start may stand on it, not below).
    ground_z_m: 0.0
    # Lockstep: before the first tick at or after the i-th of these simulation times (ascending, s), wait until resume_count >= i.
    pause_at_s: []
    # Wall time to wait at a pause, s; then go on.
    pause_timeout_s: 30.0
    # Runtime: how many pauses may be left behind (set by the orchestrator once it has done what the pause is for).
    resume_count: 0
