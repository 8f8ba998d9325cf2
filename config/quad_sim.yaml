# Parameters of the quad_sim node (PyBullet, IF750A).
# Run: ros2 run quad_cbf_ros quad_sim --ros-args --params-file config/quad_sim.yaml
# Topics: wrench_safe in; odom, /clock out.
quad_sim:
  ros__parameters:
    # Vehicle mass, kg.
    vehicle.mass: 1.5
    # Body inertia diagonal, kg m^2.
    vehicle.inertia: [0.039, 0.051, 0.102]
    # Actuator lower bounds [f_T, tau_x, tau_y, tau_z].
    limits.u_min: [0.0, -5.13, -5.13, -0.024]
    # Actuator upper bounds [f_T, tau_x, tau_y, tau_z].
    limits.u_max: [39.0, 5.13, 5.13, 0.024]
    # Initial position, m, world.
    initial_state.position_m: [0.0, 0.0, 3.0]
    # Initial velocity, m/s, world.
    initial_state.velocity_mps: [0.0, 0.0, 0.0]
    # Initial Z-Y-X roll, pitch, yaw, rad.
    initial_state.rpy_rad: [0.0, 0.0, 0.0]
    # Initial body rates, rad/s.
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
