"""
The ROS backend of ``quad_cbf_run``: start the graph, run, record, stop.

``run_ros(scenario, out_dir, ...)``:

1. writes one parameter file per node (``DIR/params/*.yaml``) from the
   scenario, so a run can be repeated node by node;
2. starts ``cbf_filter``, the nominal node (``pd_tracker`` or
   ``barrel_roll``) and ``quad_sim`` (lockstep) as separate processes,
   resolving the executables the way ``ros2 run`` does (the ament index:
   ``<prefix>/lib/quad_cbf_ros/<name>``), else from the active environment;
   the filter publishes nothing until its writers have matched the
   recorder (:data:`FILTER_HANDSHAKE`), so that the bag holds every message
   it counts as published;
3. records the topics into a rosbag2 (MCAP) bag in ``DIR/bag`` from an
   in-process node with raw (serialised) subscriptions, in simulation time
   (see :class:`_Recorder`), and keeps the raw messages to build
   ``log.csv`` from the topics afterwards;
4. starts the simulator only when every endpoint is matched, shows progress
   in simulation time, and stops everything (SIGINT, then SIGTERM, then
   SIGKILL) when the simulator finishes, a node dies, or the run stalls;
5. carries out the scenario's timed parameter changes
   (:func:`timed_parameter_events`: ``land_at_s`` sets the filter's
   ``geofence.land``) at exactly their tick: the simulator pauses there
   (its ``pause_at_s``) once the filter has answered the tick before, the
   change is made through the node's SetParameters service, and the
   simulator is let go on (its ``resume_count``); each change is recorded
   with its simulation and wall time (``parameter_events`` of the metrics),
   and the filter's fence modes as its ``cbf_status`` reports them
   (``fence_modes``).

DDS stays on this machine: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
``ROS_DOMAIN_ID`` of its own are set unless the user set them.
"""

import bisect
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

PACKAGE = 'quad_cbf_ros'
DEFAULT_DOMAIN_ID = '42'
#: topics recorded by default (relative names resolve in the namespace)
DEFAULT_RECORD = ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status',
                  '/diagnostics', '/clock', 'safe_box_markers')
TOPIC_TYPES = {
    'odom': 'nav_msgs/msg/Odometry',
    'wrench_nominal': 'geometry_msgs/msg/WrenchStamped',
    'wrench_safe': 'geometry_msgs/msg/WrenchStamped',
    'cbf_status': 'diagnostic_msgs/msg/DiagnosticArray',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
    'safe_box_markers': 'visualization_msgs/msg/MarkerArray',
    'cbf_status_marker': 'visualization_msgs/msg/MarkerArray',
}
NODE_MODULES = {
    'cbf_filter': ('quad_cbf_ros.nodes.cbf_filter_node', 'main'),
    'quad_sim': ('quad_cbf_ros.nodes.quad_sim_node', 'main'),
    'pd_tracker': ('quad_cbf_ros.nodes.nominal_nodes', 'main_pd_tracker'),
    'barrel_roll': ('quad_cbf_ros.nodes.nominal_nodes', 'main_barrel_roll'),
}


#: the run loop checks the children, the progress and for a stall this often (s)
CHECK_PERIOD_S = 0.02
#: how cbf_filter is started: it publishes nothing (its /diagnostics timer
#: runs from its start) and takes no input until its own writers have matched
#: this many subscribers of wrench_safe (the recorder's, and at a restart the
#: simulator's) and the recorder's of cbf_status and /diagnostics. Only the
#: publisher knows when it has matched a subscriber: the recorder seeing the
#: filter in its graph does not mean the filter's writers have matched the
#: recorder yet, and what a volatile writer publishes before that is lost
#: for the recorder.
FILTER_HANDSHAKE = {'start': ['-p', 'startup_subscribers:=1'],
                    'restart': ['-p', 'startup_subscribers:=2']}


class RunFailed(RuntimeError):
    """The ROS run did not complete; the message names the culprit."""


class RunDegraded(RunFailed):
    """The run completed, but a node died on the way (named)."""


def ros_environment(base=None):
    """Return a copy of the environment with DDS kept on localhost."""
    env = dict(os.environ if base is None else base)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', DEFAULT_DOMAIN_ID)
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    # children import the same quad_cbf_ros as this process (e.g. a source
    # tree that is not installed)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    parts = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if root not in parts:
        env['PYTHONPATH'] = os.pathsep.join([root] + parts)
    return env


def resolve_executable(name):
    """
    Return the argv prefix that starts node ``name``.

    Looked up like ``ros2 run``: ``<prefix>/lib/quad_cbf_ros/<name>`` of the
    package's ament prefix; else the same layout under ``sys.prefix``; else
    a console script on PATH; else ``python -c`` on the entry point.
    """
    candidates = []
    try:
        from ament_index_python.packages import get_package_prefix
        candidates.append(os.path.join(get_package_prefix(PACKAGE), 'lib',
                                       PACKAGE, name))
    except Exception:  # noqa: BLE001 - not on an ament install
        pass
    candidates.append(os.path.join(sys.prefix, 'lib', PACKAGE, name))
    for path in candidates:
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return [path]
    found = shutil.which(name)
    if found:
        return [found]
    module, func = NODE_MODULES[name]
    return [sys.executable, '-c', f'import sys; from {module} import {func}; '
            f'sys.argv[0] = {name!r}; {func}()']


def _ros_list(values):
    return [float(v) for v in values]


def land_tick(scenario):
    """
    Return the control step k the filter is told to land at, or None.

    The first ``k`` with ``k dt >= land_at_s`` (``dt = 1 / control_rate_hz``),
    the offline loop's test; None without ``land_at_s`` or when it is past
    the end of the run.
    """
    land = scenario.land_at_s
    if land is None:
        return None
    dt = 1.0 / scenario.control_rate_hz
    k = max(0, int(land * scenario.control_rate_hz) - 1)
    while k * dt < land:
        k += 1
    return k if k < scenario.steps else None


def timed_parameter_events(scenario):
    """
    Return the scenario's parameter changes during a run.

    ``[(tick k, node name, {parameter: value})]``, in order: ``land_at_s``
    sets ``geofence.land`` of cbf_filter at :func:`land_tick` (from tick 0
    it is in the filter's parameter file instead, not an event).
    """
    k = land_tick(scenario)
    if not k:
        return []
    return [(k, 'cbf_filter', {'geofence.land': True})]


def node_parameters(scenario):
    """Return {node name: parameter dict} for the scenario's graph."""
    from .nodes.common import VEHICLE_BODY, VEHICLE_FILTER, vehicle_to_parameters
    veh = scenario.vehicle
    cfg = scenario.filter_config
    vehicle = vehicle_to_parameters(veh, VEHICLE_BODY)
    rotors = vehicle_to_parameters(veh, VEHICLE_FILTER)
    plant = vehicle_to_parameters(scenario.plant.vehicle(veh))
    fence = cfg.geofence
    filt = dict(rotors, **{
        'use_sim_time': True,
        'limits.input_model': cfg.input_model,
        # the fence, always explicit: cbf_filter refuses to start without one
        'safe_box.min': _ros_list(cfg.box.min_m),
        'safe_box.max': _ros_list(cfg.box.max_m),
        'geofence.polygon_xy_m': _ros_list(fence.polygon_xy_m),
        'geofence.z_min_m': fence.z_min_m,
        'geofence.z_max_m': fence.z_max_m,
        'geofence.ground_z_m': fence.ground_z_m,
        'geofence.touchdown_speed_mps': fence.touchdown_speed_mps,
        'geofence.floor_auto_enable': fence.floor_auto_enable,
        # landing from the first step; a later land_at_s is a timed event
        'geofence.land': land_tick(scenario) == 0,
        'obstacles.spheres_m': _ros_list(cfg.obstacles.spheres_m),
        'obstacles.cylinders_m': _ros_list(cfg.obstacles.cylinders_m),
        'gains.p_xy': _ros_list(cfg.gains.p_xy),
        'gains.p_z': _ros_list(cfg.gains.p_z),
        'weights': _ros_list(cfg.weights),
        'slack_penalty': cfg.slack_penalty,
        'margin_m': cfg.margin_m,
        'buffer_m': cfg.buffer_m,
        'solver': cfg.solver,
        'exact_rescue': cfg.exact_rescue,
        'max_iterations': cfg.max_iterations,
        # -1: 'auto', the node resolves it as the core does
        'rate_limit_rps': (-1.0 if cfg.rate_limit_rps == 'auto'
                           else cfg.rate_limit_rps or 0.0),
        'rate_gain': cfg.rate_gain,
        'flip_guard_tilt_deg': cfg.flip_guard_tilt_deg or 0.0,
        'flip_exit_tilt_deg': cfg.flip_exit_tilt_deg,
        'flip_commit_rate_rps': cfg.flip_commit_rate_rps,
        'flip_commit_accel_rps2': cfg.flip_commit_accel_rps2,
        'flip_brake_decel_rps2': cfg.flip_brake_decel_rps2,
        'flip_gains': _ros_list(cfg.flip_gains),
        'disturbance.enabled': cfg.disturbance_observer,
        'disturbance.bandwidth_rps': cfg.disturbance_bandwidth_rps,
        'disturbance.rate_bound_nps': cfg.disturbance_rate_bound_nps,
        'disturbance.initial_bound_n': cfg.disturbance_initial_bound_n,
        'disturbance.timeout_s': cfg.disturbance_timeout_s,
        'disturbance.noise_sigmas': cfg.disturbance_noise_sigmas,
        'recovery': cfg.recovery,
        # lockstep runs faster than real time: a silent controller is one
        # that has not answered for half a second of wall time
        'command_timeout_s': 0.5,
    })
    st = scenario.initial_state
    sim = dict(plant, **{
        'actuator': scenario.actuator,
        'external_force_n': _ros_list(scenario.plant.external_force_n),
        'initial_state.position_m': _ros_list(st.position_m),
        'initial_state.velocity_mps': _ros_list(st.velocity_mps),
        'initial_state.rpy_rad': _ros_list(st.euler_rpy_rad),
        'initial_state.body_rates_rps': _ros_list(st.body_rates_rps),
        'physics_rate_hz': scenario.physics_rate_hz,
        'control_rate_hz': scenario.control_rate_hz,
        'lockstep': True,
        'duration_s': float(scenario.duration_s),
        'ground_contact': scenario.plant.ground_z_m is not None,
        'ground_z_m': (0.0 if scenario.plant.ground_z_m is None
                       else float(scenario.plant.ground_z_m)),
        # the simulator stands still before each timed event's tick
        # (half a tick early: its first tick k with k dt >= this is k)
        'pause_at_s': [(k - 0.5) / scenario.control_rate_hz
                       for k, _, _ in timed_parameter_events(scenario)],
    })
    nom = scenario.nominal
    if nom.kind == 'pd_tracker':
        r, g = nom.reference, nom.gains
        nominal = dict(vehicle, **{
            'use_sim_time': True,
            'reference.radial_rate_mps': r.radial_rate_mps,
            'reference.angular_rate_rps': r.angular_rate_rps,
            'reference.z0_m': r.z0_m,
            'reference.climb_rate_mps': r.climb_rate_mps,
            'reference.yaw_rad': r.yaw_rad,
            'gains.kp_pos': _ros_list(g.kp_pos),
            'gains.kd_pos': _ros_list(g.kd_pos),
            'gains.att_freq_rps': _ros_list(g.att_freq_rps),
            'gains.att_damping': g.att_damping,
            # [] (the spiral of reference.*) unless the scenario has a path
            'path.waypoints_m': ([] if nom.path is None
                                 else _ros_list(nom.path.waypoints_m)),
        })
        if nom.path is not None:
            nominal['path.speed_mps'] = nom.path.speed_mps
            nominal['path.yaw_rad'] = nom.path.yaw_rad
        nominal_name = 'pd_tracker'
    else:
        nominal = dict(vehicle, use_sim_time=True,
                       command=_ros_list(nom.command))
        nominal_name = 'barrel_roll'
    return {'cbf_filter': filt, nominal_name: nominal, 'quad_sim': sim}


def write_parameter_files(params, directory):
    """Write ``<node>.yaml`` (``/**/<node>: ros__parameters:``) per node."""
    import yaml
    os.makedirs(directory, exist_ok=True)
    paths = {}
    for name, values in params.items():
        path = os.path.join(directory, f'{name}.yaml')
        with open(path, 'w', encoding='utf-8') as fh:
            fh.write(f'# generated by quad_cbf_run for node {name}\n')
            yaml.safe_dump({f'/**/{name}': {'ros__parameters': values}}, fh,
                           sort_keys=True, default_flow_style=None)
        paths[name] = path
    return paths


class Child:
    """One node process and where its output goes."""

    def __init__(self, name, argv, env, log_path, stats_path):
        """Start ``argv`` with its output in ``log_path``."""
        self.name = name
        self.log_path = log_path
        self.stats_path = stats_path
        self.argv = list(argv)
        env = dict(env, QUAD_CBF_STATS_FILE=stats_path)
        self._log = open(log_path, 'wb')
        self.proc = subprocess.Popen(argv, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL,
                                     start_new_session=True)

    def poll(self):
        """Return the exit code, or None while running."""
        return self.proc.poll()

    def signal(self, sig):
        """Send ``sig`` if still running."""
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def tail(self, lines=15):
        """Return the last lines of the node's output."""
        try:
            self._log.flush()
            with open(self.log_path, 'rb') as fh:
                text = fh.read().decode('utf-8', 'replace')
        except OSError:
            return ''
        return '\n'.join(text.strip().splitlines()[-lines:])

    def close(self):
        """Close the output file."""
        self._log.close()

    def stats(self):
        """Return the node's stats JSON, or None."""
        try:
            with open(self.stats_path, encoding='utf-8') as fh:
                return json.load(fh)
        except (OSError, ValueError):
            return None


def stop_process_group(proc, grace_s=10.0):
    """SIGINT a process started with ``start_new_session``, SIGKILL if it stays."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def stop_children(children, grace_s=5.0, idle=None):
    """
    SIGINT everyone, then SIGTERM, then SIGKILL; wait for all.

    ``idle(timeout_s)`` is called while waiting (default: sleep), e.g. to go
    on taking the messages a node sends on its way out.
    """
    idle = idle or time.sleep
    for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 3.0),
                      (signal.SIGKILL, 3.0)):
        alive = [c for c in children if c.poll() is None]
        if not alive:
            return
        for c in alive:
            c.signal(sig)
        end = time.monotonic() + wait
        while time.monotonic() < end and any(c.poll() is None for c in alive):
            idle(0.02)


class _Recorder:
    """
    In-process node: raw subscriptions feeding the bag and the log.

    Bag log times are in simulation time, as ``ros2 bag record
    --use-sim-time`` writes them: each message is logged at the ``/clock``
    time in force when it was sent, 0 before the first ``/clock``. "In
    force" is decided from the messages' source timestamps (the DDS write
    time, one host's clock): the newest ``/clock`` written before the
    message. A message written after the newest ``/clock`` seen so far
    waits until a later ``/clock`` (or the end of the run) settles its
    time, so neither the order in which the executor hands messages over
    nor a recorder falling behind can move a message into another tick.
    With ``quad_sim`` publishing a tick's ``/clock`` before its odometry
    and ``cbf_filter`` its status before its command, every message of
    tick k (odometry, commands, status, all stamped t_k) is logged at t_k.

    The source timestamps come with each message's MessageInfo, which the
    EventsExecutor does not pass on and the SingleThreadedExecutor costs
    about 170 us of CPU a message for (about 50 here): :meth:`spin_once`
    waits on the subscriptions itself and takes every ready message.
    """

    #: /clock messages kept to place late messages (about 100 s at 200 Hz)
    CLOCK_HISTORY = 20000

    def __init__(self, node, bag, bag_topics):
        """Record into ``bag`` (or None) the resolved names in bag_topics."""
        self.node = node
        self.bag = bag
        self.bag_topics = set(bag_topics)
        self.raw = {}
        self.sim_time_ns = -1
        self._types = {}
        self._clock_source_ns = []     # source timestamps of the /clock messages
        self._clock_sim_ns = []        # and their simulation times
        self._waiting = []             # (source ns, topic, data) after the newest /clock
        self._subs = []

    def subscribe(self, rel, resolved, key=None):
        """
        Subscribe (raw, reliable, deep queue) to a topic of TOPIC_TYPES.

        Its messages are kept under ``key`` (default: ``rel``).
        """
        key = rel if key is None else key
        from rclpy.qos import QoSProfile
        from .nodes.common import CLOCK_QOS, COMMAND_QOS, ODOM_QOS
        from .nodes.markers import BOX_MARKER_QOS, STATUS_MARKER_QOS
        prof = {'odom': ODOM_QOS, '/clock': CLOCK_QOS, 'safe_box_markers': BOX_MARKER_QOS,
                'cbf_status_marker': STATUS_MARKER_QOS}.get(rel, COMMAND_QOS)
        deep = QoSProfile(history=prof.history, depth=10000,
                          reliability=prof.reliability,
                          durability=prof.durability)
        cls = _message_class(TOPIC_TYPES[rel])
        self._types[key] = cls
        self.raw[key] = []
        self._subs.append(self.node.create_subscription(
            cls, resolved, self._callback(rel, resolved, key), deep, raw=True))

    def spin_once(self, timeout_sec):
        """Wait up to ``timeout_sec`` for messages; hand every one over, with its info."""
        import contextlib
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        context = self.node.context
        if not self._subs:
            time.sleep(timeout_sec)
            return
        with contextlib.ExitStack() as stack:
            for sub in self._subs:
                stack.enter_context(sub.handle)
            stack.enter_context(context.handle)
            wait_set = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, context.handle)
            wait_set.clear_entities()
            for sub in self._subs:
                wait_set.add_subscription(sub.handle)
            wait_set.wait(int(timeout_sec * 1e9))
            ready = wait_set.get_ready_entities('subscription')
            for sub in self._subs:
                if sub.handle.pointer not in ready:
                    continue
                while True:
                    taken = sub.handle.take_message(sub.msg_type, True)
                    if taken is None:
                        break
                    sub.callback(*taken)

    def _callback(self, rel, resolved, key=None):
        store = self.raw[rel if key is None else key]
        record = self.bag is not None and resolved in self.bag_topics

        def cb(data, info):
            store.append(data)
            source_ns = info.get('source_timestamp') or info['received_timestamp']
            if rel == '/clock':
                # CDR: 4-byte header, int32 sec, uint32 nanosec (little endian)
                sec = int.from_bytes(data[4:8], 'little', signed=True)
                nsec = int.from_bytes(data[8:12], 'little')
                self.sim_time_ns = sec * 1_000_000_000 + nsec
                if self.bag is not None:
                    self._on_clock(source_ns, self.sim_time_ns)
                    if record:
                        self.bag.write(resolved, self.sim_time_ns, data)
            elif record:
                self._log(source_ns, resolved, data)
        return cb

    def _on_clock(self, source_ns, sim_ns):
        """Settle the messages written before this /clock, then keep it."""
        if self._waiting:
            before = self._clock_sim_ns[-1] if self._clock_sim_ns else 0
            still = []
            for item in self._waiting:
                if item[0] < source_ns:
                    self.bag.write(item[1], before, item[2])
                else:
                    still.append(item)
            self._waiting = still
        self._clock_source_ns.append(source_ns)
        self._clock_sim_ns.append(sim_ns)
        if len(self._clock_source_ns) > 2 * self.CLOCK_HISTORY:
            del self._clock_source_ns[:-self.CLOCK_HISTORY]
            del self._clock_sim_ns[:-self.CLOCK_HISTORY]

    def _log(self, source_ns, topic, data):
        """Write a message at the /clock time in force, or let it wait for it."""
        if not self._clock_source_ns or source_ns >= self._clock_source_ns[-1]:
            self._waiting.append((source_ns, topic, data))
            return
        i = bisect.bisect_right(self._clock_source_ns, source_ns) - 1
        self.bag.write(topic, self._clock_sim_ns[i] if i >= 0 else 0, data)

    def flush(self):
        """Write the waiting messages at the newest /clock time (call before closing)."""
        newest = self._clock_sim_ns[-1] if self._clock_sim_ns else 0
        waiting, self._waiting = self._waiting, []
        for _, topic, data in waiting:
            self.bag.write(topic, newest, data)

    def messages(self, rel):
        """Deserialise the recorded messages of a topic."""
        from rclpy.serialization import deserialize_message
        if rel not in self._types:
            return []
        cls = self._types[rel]
        return [deserialize_message(d, cls) for d in self.raw[rel]]


class _ParameterEvents:
    """
    The scenario's timed parameter changes, made while the simulator pauses.

    For each event ``(k, node, values)`` of :func:`timed_parameter_events`
    the simulator stands still before tick k (``pause_at_s``); once the
    filter's answer to tick k - 1 is recorded, :meth:`poll` sets
    ``values`` on ``node`` through its SetParameters service, waits for the
    answer and sets the simulator's ``resume_count``: the change is in
    force from tick k, as the offline loop makes it. The service calls are
    spun on a node of their own (the recorder's wait set takes only its
    subscriptions); the recorder's queues hold what arrives meanwhile.
    """

    #: wall time (s) to wait for a node's parameter service to answer
    CALL_TIMEOUT_S = 10.0

    def __init__(self, context, namespace, events, period_ns):
        """Create the service clients of the nodes the events change."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.executors import SingleThreadedExecutor
        self.events = list(events)
        self.period_ns = period_ns
        self.done = []
        if not self.events:
            return
        import rclpy
        self.node = rclpy.create_node('quad_cbf_run_events', context=context,
                                      namespace=namespace,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        names = {name for _, name, _ in self.events} | {'quad_sim'}
        self.clients = {name: self.node.create_client(SetParameters,
                                                      f'{name}/set_parameters')
                        for name in names}
        self.resumed = 0

    def ready(self):
        """Tell whether the services of the nodes the events change are up."""
        return all(self.clients[name].service_is_ready() for _, name, _ in self.events)

    def _call(self, name, values):
        """Set ``values`` on node ``name``; return (successful, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg()
                          for k, v in values.items()]
        client = self.clients[name]
        if not client.wait_for_service(timeout_sec=self.CALL_TIMEOUT_S):
            return False, f'{name} offers no set_parameters service'
        future = client.call_async(req)
        self.executor.spin_until_future_complete(future, timeout_sec=self.CALL_TIMEOUT_S)
        if not future.done():
            return False, f'no answer from {name} within {self.CALL_TIMEOUT_S} s'
        results = future.result().results
        bad = [r.reason for r in results if not r.successful]
        return not bad, '; '.join(bad)

    def poll(self, answered_ns):
        """
        Make the next change if the filter has answered the tick before it.

        ``answered_ns``: the newest wrench_safe stamp recorded. Returns a
        note for each change made (failed ones say so).
        """
        notes = []
        while self.events and answered_ns >= (self.events[0][0] - 1) * self.period_ns:
            k, name, values = self.events.pop(0)
            t0 = time.perf_counter()
            ok, reason = self._call(name, values)
            self.resumed += 1
            resumed, why = self._call('quad_sim', {'resume_count': self.resumed})
            record = {'tick': k, 't_s': k * self.period_ns * 1e-9, 'node': name,
                      'parameters': values, 'successful': ok,
                      'wall_ms': (time.perf_counter() - t0) * 1e3,
                      'simulator_resumed': resumed}
            if reason:
                record['reason'] = reason
            self.done.append(record)
            text = (f'set {values} on {name} at {record["t_s"]:.3f} s simulation time'
                    + ('' if ok else f' FAILED: {reason}'))
            if not resumed:
                text += f'; the simulator did not take resume_count: {why}'
            notes.append(text)
        return notes

    def overrides(self, name):
        """
        Return ``-p`` arguments that start ``name`` with the changes made so far.

        A restarted node starts from its parameter file: without these, a
        filter restarted after the land event would fly the fence floor again.
        """
        args = []
        for record in self.done:
            if record['node'] == name and record['successful']:
                for key, value in record['parameters'].items():
                    text = str(value).lower() if isinstance(value, bool) else repr(value)
                    args += ['-p', f'{key}:={text}']
        return args

    def close(self):
        """Release the clients' node."""
        if getattr(self, 'node', None) is not None:
            self.executor.shutdown()
            self.node.destroy_node()
            self.node = None


def fence_mode_changes(status):
    """
    Return ``[[t_s, mode], ...]``: the filter's fence mode where it changes.

    ``status``: {stamp ns: the step's DiagnosticStatus} (its ``fence_mode``
    key, as cbf_status reports it), taken in stamp order: the first entry
    is the mode of the first step.
    """
    out = []
    for t in sorted(status):
        mode = next((kv.value for kv in status[t].values if kv.key == 'fence_mode'), None)
        if mode is not None and (not out or out[-1][1] != mode):
            out.append([t * 1e-9, mode])
    return out


def _message_class(type_name):
    pkg, _, name = type_name.split('/')
    mod = __import__(f'{pkg}.msg', fromlist=[name])
    return getattr(mod, name)


def build_log(recorder):
    """
    Build the RunLog from the recorded topics, one row per odom tick.

    Returns ``(log, incomplete rows, fence mode changes)`` (the last from
    cbf_status, :func:`fence_mode_changes`).
    """
    from .core.scenarios.runlog import RunLog
    from .nodes.common import odometry_to_state, stamp_to_ns, wrench_to_command
    odom = {stamp_to_ns(m.header.stamp): m for m in recorder.messages('odom')}
    nom = {stamp_to_ns(m.header.stamp): m
           for m in recorder.messages('wrench_nominal')}
    safe = {stamp_to_ns(m.header.stamp): m
            for m in recorder.messages('wrench_safe')}
    status = {}
    if 'cbf_status' in recorder.raw:
        for m in recorder.messages('cbf_status'):
            status[stamp_to_ns(m.header.stamp)] = m.status[0]
    # a row per tick the filter answered; u_nom is NaN where the nominal
    # controller was silent (dead) and the filter answered for it
    stamps = sorted(s for s in odom if s in safe)
    n = len(stamps)
    log = RunLog(t=np.array(stamps, dtype=float) * 1e-9,
                 state=np.empty((n, 13)), u_nom=np.empty((n, 4)),
                 u_safe=np.empty((n, 4)), slack=np.zeros(n),
                 status=np.empty(n, dtype=object),
                 filter_time_s=np.full(n, np.nan))
    for i, s in enumerate(stamps):
        log.state[i] = odometry_to_state(odom[s])
        log.u_nom[i] = wrench_to_command(nom[s]) if s in nom else np.nan
        log.u_safe[i] = wrench_to_command(safe[s])
        st = status.get(s)
        if st is not None:
            log.status[i] = st.message
            vals = {kv.key: kv.value for kv in st.values}
            slack = float(vals.get('slack_m', 'nan'))
            log.slack[i] = slack if np.isfinite(slack) else 0.0
            us = float(vals.get('solve_time_us', 'nan'))
            log.filter_time_s[i] = us * 1e-6
        else:
            log.status[i] = 'unknown'
    incomplete = len(odom) - n
    return log, incomplete, fence_mode_changes(status)


def fleet_parameters(scenario):
    """
    Return ({vehicle name: {node name: parameters}}, quad_sim's parameters).

    A multi-vehicle scenario's graph: per vehicle (namespace ``/<name>``)
    its cbf_filter and nominal node, as :func:`node_parameters` of the
    vehicle alone, the filter given the other vehicles' ``odom`` and
    ``wrench_safe`` (absolute names in the run's namespace ``prefix``, set
    by :func:`run_ros`) and the separation (``neighbors.*``); one quad_sim
    flying every vehicle (``bodies``) on one ``/clock``.
    """
    per = {}
    sims = []
    for i, v in enumerate(scenario.vehicles):
        params = node_parameters(scenario.single(i))
        sims.append(params.pop('quad_sim'))
        per[v.name] = params
    sim = dict(sims[0])
    sim['bodies'] = [v.name for v in scenario.vehicles]
    for key in ('initial_state.position_m', 'initial_state.velocity_mps',
                'initial_state.rpy_rad', 'initial_state.body_rates_rps'):
        sim[key] = [x for s in sims for x in s[key]]
    return per, sim


def neighbor_parameters(scenario, name, prefix='/'):
    """Return the ``neighbors.*`` parameters of vehicle ``name``'s cbf_filter."""
    nb = scenario.filter_config.neighbors
    others = [v.name for v in scenario.vehicles if v.name != name]
    return {'neighbors.odom_topics': [f'{prefix}{o}/odom' for o in others],
            'neighbors.wrench_topics': [f'{prefix}{o}/wrench_safe' for o in others],
            'neighbors.separation_m': float(nb.separation_m),
            'neighbors.timeout_s': float(nb.timeout_s),
            'neighbors.share': float(nb.share)}


class _VehicleView:
    """One vehicle's topics of a fleet's recorder, under their own names."""

    def __init__(self, recorder, prefix):
        self._rec = recorder
        self._prefix = prefix
        self.raw = {rel: recorder.raw[prefix + rel] for rel in TOPIC_TYPES
                    if not rel.startswith('/') and prefix + rel in recorder.raw}

    def messages(self, rel):
        return self._rec.messages(self._prefix + rel)


def run_ros(scenario, out_dir, record=DEFAULT_RECORD, namespace='',
            progress=None, stall_timeout_s=30.0, startup_timeout_s=60.0,
            max_filter_restarts=3, on_event=None, executables=None):
    """
    Run ``scenario`` through the ROS graph; return (log, wall_s, extra).

    ``extra`` holds ROS-specific metrics (lockstep misses, bag and publish
    counts, node failures). A nominal node that dies is reported and the run
    goes on (the filter answers for it); a filter that dies is restarted up
    to ``max_filter_restarts`` times; then RunDegraded is raised at the end.
    A dead simulator, a stall or a signal raise RunFailed at once. The bag
    is closed and readable in every case; ``on_event(text)`` hears about
    failures as they happen. ``executables`` maps a node name to the argv
    prefix that starts it instead of :func:`resolve_executable`'s (the
    benchmarks run bare stand-in nodes this way).

    A scenario with several vehicles (:func:`fleet_parameters`): each
    vehicle's cbf_filter and nominal node run in the namespace
    ``<namespace>/<vehicle name>``, one quad_sim flies them all, the bag
    holds every vehicle's topics (``record``, resolved in each vehicle's
    namespace; ``/clock`` and ``/diagnostics`` once) and ``log`` is
    {vehicle name: RunLog}.
    """
    env = ros_environment()
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'ROS_DOMAIN_ID',
                                           'RMW_IMPLEMENTATION')})
    import rclpy

    def command(name):
        if executables and name in executables:
            return list(executables[name])
        return resolve_executable(name)

    ns = namespace.strip('/')
    prefix = f'/{ns}/' if ns else '/'
    fleet = bool(scenario.vehicles)
    logs_dir = os.path.join(out_dir, 'logs')
    os.makedirs(logs_dir, exist_ok=True)
    pdir = os.path.join(out_dir, 'params')
    stats_dir = os.path.join(out_dir, 'stats')
    os.makedirs(stats_dir, exist_ok=True)
    extra = {}
    if fleet:
        per, sim_params = fleet_parameters(scenario)
        enforce = scenario.filter_config.neighbors.count > 0
        if enforce:
            for name in per:
                per[name]['cbf_filter'].update(neighbor_parameters(scenario, name, prefix))
        extra['neighbors_enforced'] = enforce
        # (vehicle name, namespace relative to the run's, node parameters)
        groups = [(name, f'{ns}/{name}' if ns else name, params)
                  for name, params in per.items()]
        paths = {}
        for name, _, params in groups:
            for node_name, path in write_parameter_files(
                    params, os.path.join(pdir, name)).items():
                paths[f'{name}/{node_name}'] = path
        paths['quad_sim'] = write_parameter_files({'quad_sim': sim_params}, pdir)['quad_sim']
        sim_ns = ns
        # every odom: its nominal, its filter, the recorder, the others' filters
        sim_subscribers = 3 + (len(groups) - 1 if enforce else 0)
        restart_handshake = ['-p', 'startup_subscribers:='
                             f'{2 + (len(groups) - 1 if enforce else 0)}']
    else:
        params = node_parameters(scenario)
        paths = write_parameter_files(params, pdir)
        sim_params = params.pop('quad_sim')
        groups = [(None, ns, params)]
        sim_ns = ns
        sim_subscribers = 3
        restart_handshake = FILTER_HANDSHAKE['restart']

    def absolute(group_ns, topic):
        if topic.startswith('/'):
            return topic
        return f'/{group_ns}/{topic}' if group_ns else '/' + topic

    record = tuple(record or ())
    unknown = [t for t in record if t not in TOPIC_TYPES]
    if unknown:
        raise RunFailed(f'cannot record {unknown}: known topics are {sorted(TOPIC_TYPES)}')
    # (key in the recorder, topic of TOPIC_TYPES, resolved name): keys are the
    # relative names for one vehicle, the resolved ones for several
    topics = {}
    for name, gns, _ in groups:
        for t in set(DEFAULT_RECORD) | set(record):
            res = absolute(gns, t)
            key = t if not fleet or t.startswith('/') else res
            topics[key] = (t, res)
    bag_topics = sorted({topics[k][1] for k in topics if topics[k][0] in record})
    bag = None
    if record:
        from .bag import BagRecorder, make_qos
        bag_dir = os.path.join(out_dir, 'bag')
        if os.path.exists(bag_dir):
            shutil.rmtree(bag_dir)
        # latched, as the filter offers it: `ros2 bag play` latches it too
        latched = {res: make_qos(durability='transient_local', depth=1)
                   for t, res in topics.values() if t == 'safe_box_markers' and t in record}
        bag = BagRecorder(bag_dir, {res: TOPIC_TYPES[t] for t, res in topics.values()
                                    if t in record}, offered_qos=latched)
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    node = rclpy.create_node('quad_cbf_run_recorder', context=context,
                             namespace=('/' + ns) if ns else None,
                             start_parameter_services=False)
    rec = _Recorder(node, bag, set(bag_topics))
    period_ns = int(round(1e9 / scenario.control_rate_hz))
    events = _ParameterEvents(context, ('/' + ns) if ns else None,
                              [] if fleet else timed_parameter_events(scenario), period_ns)
    executor = rec                    # the node has nothing but these subscriptions

    def keys_of(t):
        return [k for k, (rel, _) in topics.items() if rel == t]

    # the log needs the first four; odom is subscribed last (see below);
    # /diagnostics always, recorded or not: the filter's start-up handshake
    # waits for a subscriber there (see FILTER_HANDSHAKE)
    for t in ('wrench_nominal', 'wrench_safe', 'cbf_status', '/clock', '/diagnostics'):
        for key in keys_of(t):
            rec.subscribe(t, topics[key][1], key=key)
    for t in ('safe_box_markers', 'cbf_status_marker'):
        if t in record:
            for key in keys_of(t):
                rec.subscribe(t, topics[key][1], key=key)
    children = []
    t_start = time.perf_counter()
    failure = None
    failures, notes = {}, []
    interrupted = []

    def on_signal(signum, frame):
        interrupted.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        def ros_args(group_ns):
            return ['--ros-args'] + (['-r', f'__ns:=/{group_ns}'] if group_ns else [])

        argvs = {}
        for name, gns, params in groups:
            for node_name in params:
                child = f'{name}/{node_name}' if name else node_name
                argvs[child] = (command(node_name) + ros_args(gns)
                                + ['--params-file', paths[child]])
        for child, argv in argvs.items():
            if child.rsplit('/', 1)[-1] == 'cbf_filter':
                # the recorder takes wrench_safe: the filter publishes nothing
                # until its writers have matched the recorder's subscriptions
                # (its /diagnostics timer runs from its start)
                argv = argv + FILTER_HANDSHAKE['start']
            log_name = child.replace('/', '.')
            children.append(Child(child, argv, env, os.path.join(logs_dir, f'{log_name}.log'),
                                  os.path.join(stats_dir, f'{log_name}.json')))
        # wait until the filters and the nominal nodes are up and matched
        need = {}
        for _, gns, _ in groups:
            need.update({absolute(gns, 'wrench_nominal'): (1, 2),
                         absolute(gns, 'wrench_safe'): (1, 1),
                         absolute(gns, 'cbf_status'): (1, 1)})
        _wait_graph(node, executor, children, need, startup_timeout_s, interrupted,
                    ready=events.ready)
        # odom last: the simulator starts once it sees its subscribers
        # (nominal, filter, recorder; the other vehicles' filters), i.e. once
        # the whole graph is matched
        for key in keys_of('odom'):
            rec.subscribe('odom', topics[key][1], key=key)
        sim_argv = (command('quad_sim') + ros_args(sim_ns)
                    + ['--params-file', paths['quad_sim'],
                       '-p', f'start_after_subscribers:={sim_subscribers}'])
        sim = Child('quad_sim', sim_argv, env, os.path.join(logs_dir, 'quad_sim.log'),
                    os.path.join(stats_dir, 'quad_sim.json'))
        children.append(sim)
        last_t, last_change = -1, time.monotonic()
        total = scenario.duration_s
        t_loop = None
        dead, restarts = [], 0
        safe_keys = keys_of('wrench_safe')
        while True:
            # take every message of the next CHECK_PERIOD_S without coming
            # back here for each one: the checks below (a waitpid per child,
            # the progress) once per message cost as much as recording it
            end_slice = time.monotonic() + CHECK_PERIOD_S
            while True:
                left = end_slice - time.monotonic()
                if left <= 0.0:
                    break
                executor.spin_once(timeout_sec=left)
            if interrupted:
                raise RunFailed(f'interrupted by signal {interrupted[0]}')
            if events.events and rec.raw['wrench_safe']:
                # CDR: 4-byte header, then the header's stamp (int32 sec, uint32 ns)
                data = rec.raw['wrench_safe'][-1]
                answered = (int.from_bytes(data[4:8], 'little', signed=True) * 1_000_000_000
                            + int.from_bytes(data[8:12], 'little'))
                for text in events.poll(answered):
                    if on_event is not None:
                        on_event(text)
            code = sim.poll()
            if code is not None:
                if code != 0:
                    raise RunFailed(f'node quad_sim exited with code {code}:\n'
                                    + sim.tail())
                break
            for i, c in enumerate(children):
                if c is sim or c.poll() is None or c in dead:
                    continue
                dead.append(c)
                failures[c.name] = c.poll()
                note = (f'node {c.name} died (exit code {c.poll()}) at '
                        f'{max(rec.sim_time_ns, 0) * 1e-9:.3f} s simulation time')
                is_filter = c.name.rsplit('/', 1)[-1] == 'cbf_filter'
                if is_filter and restarts < max_filter_restarts:
                    restarts += 1
                    # the simulator and the recorder take wrench_safe: the
                    # new filter answers only once both have matched it
                    # (else the bag and the log miss its first answers; at
                    # the first start the simulator starts after the filter)
                    argv = (argvs[c.name] + restart_handshake
                            + events.overrides('cbf_filter'))
                    children.append(Child(c.name, argv, env,
                                          c.log_path + f'.restart{restarts}',
                                          c.stats_path + f'.restart{restarts}'))
                    note += f'; restarted it ({restarts}/{max_filter_restarts})'
                elif is_filter:
                    raise RunFailed(note + ' and the restart budget is spent:\n'
                                    + c.tail())
                else:
                    note += ('; continuing: the filter answers for the silent '
                             'controller')
                notes.append(note)
                if on_event is not None:
                    on_event(note)
            if rec.sim_time_ns != last_t:
                last_t, last_change = rec.sim_time_ns, time.monotonic()
                if t_loop is None:
                    t_loop = time.perf_counter()
                if progress is not None and last_t >= 0:
                    progress(last_t * 1e-9, total)
            elif time.monotonic() - last_change > stall_timeout_s:
                raise RunFailed(f'the run stalled: simulation time stuck at '
                                f'{max(last_t, 0) * 1e-9:.3f} s for {stall_timeout_s} s'
                                f' (quad_sim output:\n{sim.tail()})')
        # drain what is still in flight
        end = time.monotonic() + 1.0
        expected = int(round(scenario.duration_s * scenario.control_rate_hz))
        while time.monotonic() < end and min(len(rec.raw[k]) for k in safe_keys) < expected:
            executor.spin_once(timeout_sec=0.02)
        if progress is not None:
            progress(total, total)
        if t_loop is not None:
            loop = time.perf_counter() - t_loop
            extra['startup_wall_s'] = t_loop - t_start
            extra['loop_wall_s'] = loop
            extra['loop_real_time_factor'] = (rec.sim_time_ns * 1e-9
                                              + 1.0 / scenario.control_rate_hz) / loop
    except RunFailed as exc:
        failure = exc
    finally:
        # go on recording while they stop: what a node sends before it exits
        # is lost if it is not taken before the node's writers go away
        stop_children(children, idle=executor.spin_once)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        for s, h in old.items():
            signal.signal(s, h)
        if bag is not None:
            rec.flush()
            bag.close()
        for c in children:
            c.close()
        events.close()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    wall = time.perf_counter() - t_start
    by_node = {}                     # a restarted node's counts replace its own
    for c in children:
        st = c.stats()
        if st:
            by_node.setdefault(c.name, {}).update(st.get('published', {}))
            if c.name == 'quad_sim':
                extra['lockstep_misses'] = st['counts'].get('misses')
                if st['counts'].get('pauses'):
                    # a pause that timed out: its change came later than its tick
                    extra['pause_timeouts'] = st['counts'].get('pause_timeouts')
            if c.name == 'cbf_filter':
                extra['filter_counts'] = st['counts']
            elif c.name.endswith('/cbf_filter'):
                extra.setdefault('filter_counts', {})[c.name.rsplit('/', 1)[0]] = st['counts']
    published = {}                   # /diagnostics: every filter's
    for counts in by_node.values():
        for topic, count in counts.items():
            published[topic] = published.get(topic, 0) + count
    extra['published_counts'] = published
    if bag is not None:
        extra['bag_counts'] = dict(bag.counts)
        extra['bag_complete'] = all(
            extra['bag_counts'].get(t, 0) == published.get(t)
            for t in extra['bag_counts'] if t in published)
    extra['node_exit_codes'] = {c.name: c.poll() for c in children}
    extra['node_failures'] = failures
    extra['filter_restarts'] = sum(1 for c in children
                                   if c.name.rsplit('/', 1)[-1] == 'cbf_filter') - len(groups)
    extra['events'] = notes
    if fleet:
        log, incomplete, modes = {}, {}, {}
        for name, gns, _ in groups:
            log[name], incomplete[name], modes[name] = build_log(
                _VehicleView(rec, absolute(gns, '')))
        modes = {k: v for k, v in modes.items()
                 if v and (len(v) > 1 or v[0][1] != 'fenced')}
    else:
        log, incomplete, modes = build_log(rec)
        modes = modes if modes and (len(modes) > 1 or modes[0][1] != 'fenced') else None
    extra['incomplete_rows'] = incomplete
    if modes:
        extra['fence_modes'] = modes
    if events.done or events.events:
        extra['parameter_events'] = events.done
        extra['parameter_events_missed'] = [
            {'tick': k, 'node': name, 'parameters': values}
            for k, name, values in events.events]
    failed_events = [e for e in events.done if not (e['successful'] and e['simulator_resumed'])]
    if failed_events or events.events:
        # the scenario was not flown as given: its change was not made (in time)
        notes.append(f'{len(failed_events) + len(events.events)} timed parameter change(s) '
                     'failed or were not made (parameter_events)')
    if failure is None and (failures or failed_events or events.events):
        failure = RunDegraded('; '.join(notes))
    if failure is not None:
        failure.log = log
        failure.wall = wall
        failure.extra = extra
        raise failure
    return log, wall, extra


def _wait_graph(node, executor, children, need, timeout_s, interrupted, ready=None):
    """Spin until every topic has its (publishers, subscribers) counts (and ``ready()``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        executor.spin_once(timeout_sec=0.05)
        if interrupted:
            raise RunFailed(f'interrupted by signal {interrupted[0]}')
        for c in children:
            if c.poll() is not None:
                raise RunFailed(f'node {c.name} died during start-up (exit code '
                                f'{c.poll()}):\n' + c.tail())
        ok = all(node.count_publishers(t) >= p and node.count_subscribers(t) >= s
                 for t, (p, s) in need.items())
        if ok and (ready is None or ready()):
            return
        if time.monotonic() > deadline:
            state = {t: (node.count_publishers(t), node.count_subscribers(t))
                     for t in need}
            raise RunFailed(f'the graph did not come up within {timeout_s} s '
                            f'(publishers, subscribers per topic: {state})')
