# Parameters of the pd_tracker node (the paper's spiral).
# Run: ros2 run quad_cbf_ros pd_tracker --ros-args --params-file config/pd_tracker.yaml
# Topics: odom in; wrench_nominal out.
# Keyed '/**': any node name, any namespace (-r __ns:=/quad1 too);
# a key 'pd_tracker' would match /pd_tracker only.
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
    # frame_id of the published command.
    body_frame: 'base_link'
    # Spiral radius growth a, m/s.
    reference.radial_rate_mps: 0.025
    # Spiral angular rate w, rad/s.
    reference.angular_rate_rps: 0.2
    # Spiral start height, m.
    reference.z0_m: 3.0
    # Spiral climb rate, m/s.
    reference.climb_rate_mps: 0.06
    # Yaw reference, rad.
    reference.yaw_rad: 0.0
    # Position P gains, 1/s^2.
    gains.kp_pos: [2.0, 2.0, 3.0]
    # Velocity D gains, 1/s.
    gains.kd_pos: [2.5, 2.5, 3.0]
    # Attitude loop natural frequencies, rad/s.
    gains.att_freq_rps: [12.0, 12.0, 4.0]
    # Attitude loop damping ratio.
    gains.att_damping: 0.9
    # Waypoints [x1, y1, z1, x2, ...], m, world: the tracker follows the straight segments from the first (at t = 0) at path.speed_mps, then holds the last; [] (default): the spiral of reference.*.
    path.waypoints_m: []
    # Speed along the waypoint path, m/s (> 0).
    path.speed_mps: 0.5
    # Yaw reference along the waypoint path, rad.
    path.yaw_rad: 0.0
