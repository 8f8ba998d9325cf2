# Parameters of the cbf_filter node (defaults; the paper's spiral box).
# The node refuses to start without a fence: safe_box.min and safe_box.max,
# or geofence.polygon_xy_m.
# Run: ros2 run quad_cbf_ros cbf_filter --ros-args --params-file config/cbf_filter.yaml
# Topics: odom, wrench_nominal in; wrench_safe, cbf_status, /diagnostics,
#         safe_box_markers (RViz/Foxglove: fence, obstacles), cbf_status_marker out.
# Keyed '/**': any node name, any namespace (-r __ns:=/quad1 too);
# a key 'cbf_filter' would match /cbf_filter only.
/**:
  ros__parameters:
    # Safe box lower corner, m, world frame [x, y, z].
    safe_box.min: [-1.0, -1.0, 2.0]
    # Safe box upper corner, m, world frame [x, y, z].
    safe_box.max: [1.0, 1.0, 6.0]
    # Fence polygon in the world x-y plane, m: [x1, y1, x2, y2, ...], convex, at least 3 vertices, either orientation; [] (default): safe_box is the fence.
    geofence.polygon_xy_m: []
    # Floor of the polygon fence, m (world z).
    geofence.z_min_m: 2.0
    # Ceiling of the polygon fence, m (> z_min_m).
    geofence.z_max_m: 6.0
    # Height of the vehicle's centre when it stands on the ground, m (below the floor): where landing lowers the floor to.
    geofence.ground_z_m: 0.0
    # Largest descent speed at geofence.ground_z_m while landing, m/s (> 0).
    geofence.touchdown_speed_mps: 0.5
    # true: a vehicle that starts below the floor may climb in (takeoff); the floor holds from its first step inside. false: the floor from the start.
    geofence.floor_auto_enable: true
    # true: landing, the floor is lowered to geofence.ground_z_m; false: the floor of the fence (set at runtime to land).
    geofence.land: false
    # Keep-out spheres, m, world frame: [cx, cy, cz, r, ...] (r > 0); [] (default): none.
    obstacles.spheres_m: []
    # Keep-out vertical pillars, infinite in z, m, world frame: [cx, cy, r, ...] (r > 0); [] (default): none.
    obstacles.cylinders_m: []
    # Other vehicles' odometry topics (nav_msgs/Odometry, header.frame_id this vehicle's world frame), e.g. ['/quad2/odom']; the filter keeps neighbors.separation_m from each; [] (default): none. Read at start.
    neighbors.odom_topics: []
    # Optional: [] or, in the same order, each neighbour's filtered command (wrench_safe, geometry_msgs/WrenchStamped), for its acceleration (used with neighbors.share 1; same airframe assumed). Read at start.
    neighbors.wrench_topics: []
    # Least distance between the vehicles' centres, m (> 0); covers both sizes.
    neighbors.separation_m: 1.0
    # A neighbour state older than this (odometry stamps, s) is stale: kept clear of as a ball growing at its last speed (> 0).
    neighbors.timeout_s: 0.5
    # Share of the separation this filter takes, in (0, 1]: 0.5 when every neighbour runs this filter too, 1.0 when none does.
    neighbors.share: 0.5
    # ECBF gains p1..p4 of the x and y axes (> 0).
    gains.p_xy: [1.0, 4.0, 5.0, 5.0]
    # ECBF gains p1..p4 of the z axis (> 0).
    gains.p_z: [1.0, 5.0, 10.0, 10.0]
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
    # Radius of a ball around the centre that holds the vehicle, props included, m (>= 0; 0: a point): the fence is shrunk and every obstacle grown by it.
    vehicle.radius_m: 0.0
    # The filter's input set: 'rotors' (every command one the four rotors can make, and in the input box) or 'box' (the input box alone, as in the paper).
    limits.input_model: 'rotors'
    # QP weights of (f_T, tau_x, tau_y, tau_z) (> 0).
    weights: [1.0, 1.0, 1.0, 1.0]
    # Cost of relaxing a row, per m of slack (> 0).
    slack_penalty: 100000.0
    # Shrink the safe box by this on every face, m (>= 0).
    margin_m: 0.0
    # The QP aims this far inside each row, m (>= 0).
    buffer_m: 0.001
    # QP solver: 'dense' (default, exact active set), 'osqp' or 'daqp'.
    solver: 'dense'
    # With osqp: hand a QP OSQP stops short on to DAQP.
    exact_rescue: true
    # Iteration limit of the QP solver (> 0).
    max_iterations: 500
    # Body-rate barrier |omega_x|, |omega_y| <= this, rad/s; 0 disables; -1: the input model's default (10 with rotors, off with box; docs/filter.md).
    rate_limit_rps: -1.0
    # alpha of the body-rate barrier, 1/s (> 0).
    rate_gain: 10.0
    # Flip gate: brake the tilt before this unless a backup flip (one the rotors can fly) is covered, deg; 0 disables.
    flip_guard_tilt_deg: 0.0
    # Flip gate: tilt on the far side where thrust counts again, deg.
    flip_exit_tilt_deg: 90.0
    # Flip gate: body rate of the backup flip, rad/s.
    flip_commit_rate_rps: 8.0
    # Flip gate: spin-up of the backup flip, rad/s^2.
    flip_commit_accel_rps2: 60.0
    # Flip gate: deceleration the brake assumes, rad/s^2.
    flip_brake_decel_rps2: 60.0
    # Flip gate: alpha of the brake and budget rows, 1/s.
    flip_gains: [10.0, 10.0]
    # Estimate the external force (wind, mass and thrust error) from the odometry and the commands; shift and tighten the rows by it (docs/robustness.md).
    disturbance.enabled: true
    # Bandwidth L of the disturbance observer, rad/s (> 0).
    disturbance.bandwidth_rps: 3.0
    # Assumed bound on the rate of change of the force, N/s per axis (>= 0); adds rate / L to the bound.
    disturbance.rate_bound_nps: 1.0
    # Assumed bound on the force when the observer (re)starts, N per axis (>= 0).
    disturbance.initial_bound_n: 2.0
    # A gap in the odometry longer than this restarts the observer, s (> 0).
    disturbance.timeout_s: 0.1
    # The bound covers this many standard deviations of the estimate's noise (>= 0).
    disturbance.noise_sigmas: 3.0
    # When no command meets the rows: 'backup' (least relaxation, but enough thrust to level, with levelling torques) or 'least_violation'.
    recovery: 'backup'
    # With recovery 'backup' and a box fence: choose the backup law among its variants by flying each ahead on the model (true), or the default law alone (false).
    predictive_recovery: true
    # With the predictive recovery and a box fence: refuse a filtered command from which no backup keeps the vehicle in the box on the model, and fly the backup instead (true; up to eight rollouts a step), or not (false).
    gatekeeper: false
    # Odometry older than this (node clock, s) is stale (> 0).
    state_timeout_s: 0.1
    # Command when the state is stale: 'level_hover' (zero torque, thrust m g / cos(last tilt)), 'zero_thrust' or 'hold_last'.
    stale_fallback: 'level_hover'
    # No nominal command for this long (wall clock, s) while odometry flows triggers on_command_timeout (> 0).
    command_timeout_s: 0.1
    # 'hover': answer each odometry with the filtered built-in level-and-hover controller; 'silent': publish nothing.
    on_command_timeout: 'hover'
    # Wall time to wait for the odometry a command is stamped for before using the newest one, s (>= 0).
    odom_match_timeout_s: 0.05
    # Expected odom header.frame_id; '' accepts any.
    world_frame: 'world'
    # Expected odom child_frame_id and command frame_id; '' accepts any.
    body_frame: 'base_link'
    # false: publish the (validated, clipped) nominal unfiltered.
    enabled: true
    # Period of /diagnostics, wall-clock s (> 0).
    diagnostics_period_s: 1.0
    # Period of cbf_status_marker, wall-clock s (>= 0); 0 disables it.
    status_marker_period_s: 0.2
    # At start, wait (up to 5 s wall clock) until wrench_safe has this many subscribers, and cbf_status and /diagnostics one each (a recorder), before publishing or taking anything (>= 0; 0: no wait; read at start), so that a recorder gets every message the filter publishes.
    startup_subscribers: 0
