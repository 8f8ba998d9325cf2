# Parameters of the barrel_roll node (the paper's constant command).
# Run: ros2 run quad_cbf_ros barrel_roll --ros-args --params-file config/barrel_roll_node.yaml
# Topics: odom in; wrench_nominal out.
# Keyed '/**': any node name, any namespace (-r __ns:=/quad1 too);
# a key 'barrel_roll' would match /barrel_roll only.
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
    # Constant command [f_T N, tau_x, tau_y, tau_z N m].
    command: [19.67, 0.0, -5.13, 0.0]
