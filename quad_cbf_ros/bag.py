"""
Record the run's topics to a rosbag2 bag (MCAP storage) and read it back.

The bag is written the way ROS 2 Jazzy's own ``ros2 bag record`` writes one,
so that ``ros2 bag info`` and ``ros2 bag play`` of a Jazzy install take it:

* a bag directory holding ``metadata.yaml`` (rosbag2 metadata version 9, the
  version Jazzy's rosbag2 0.26 writes: QoS profiles serialized as a YAML list
  with policy names, and a ``type_description_hash`` per topic) and one MCAP
  file (profile ``ros2``);
* CDR payloads exactly as they came off the wire (``raw=True``
  subscriptions), type names such as ``nav_msgs/msg/Odometry``;
* one ``ros2msg`` schema per type holding the full message definition with its
  dependencies, and per channel the ``offered_qos_profiles`` and the RIHS01
  ``topic_type_hash`` (as Jazzy's MCAP storage plugin does);
* a ``rosbag2`` metadata record inside the MCAP with the serialized metadata;
* ``ros_distro: jazzy`` in both (rosbags itself writes ``rosbags``).

Log times are whatever the caller passes to :meth:`BagRecorder.write`: the
orchestrator passes simulation time (the ``/clock`` in force), as
``ros2 bag record --use-sim-time`` does, so the bag's starting time and
duration are simulation times and ``ros2 bag play --clock`` replays the run
at its own pace.

Writing is done by the pure-Python ``rosbags`` library (Jazzy type store); no
rosbag2 C++ library is needed. Neither ``rclpy`` nor ``rosbags`` is imported
when this module is imported.

Threading and signals: :meth:`BagRecorder.write` only hands the message to a
queue; one background thread owns the storage and does all file I/O, and it
also writes the summary and ``metadata.yaml`` on close. Python runs signal
handlers in the main thread only, so a handler can never interrupt a
half-written record, and :meth:`BagRecorder.close` may be called from a
signal handler even when that handler interrupted a :meth:`BagRecorder.write`
in the same thread (the lock is re-entrant and the writer thread never takes
it).
"""

import atexit
import collections
import functools
import io
import pathlib
import queue
import re
import shutil
import threading

import yaml

#: rosbag2 metadata version written by ROS 2 Jazzy (rosbag2 0.26.x).
JAZZY_METADATA_VERSION = 9
#: rosbag2 storage plugin identifier of the bags written here.
STORAGE_ID = 'mcap'
#: Serialization format of every topic.
SERIALIZATION_FORMAT = 'cdr'
#: ``ros_distro`` of the metadata, as rosbag2 of ROS 2 Jazzy writes it (the
#: messages are Jazzy's, see :func:`typestore`).
ROS_DISTRO = 'jazzy'
_ROS_DISTRO_RE = re.compile(r'^(\s*ros_distro:)[^\n]*$', re.M)

#: Topics of a run, as they are named by the nodes (relative names take the
#: node namespace, see :func:`resolve_topics`), to their type names.
DEFAULT_TOPICS = {
    'odom': 'nav_msgs/msg/Odometry',
    'wrench_nominal': 'geometry_msgs/msg/WrenchStamped',
    'wrench_safe': 'geometry_msgs/msg/WrenchStamped',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
}

# RMW_DURATION_INFINITE (2**63 - 1 ns) as rosbag2 writes it.
_INFINITE_NS = 2 ** 63 - 1
_NAME_RE = re.compile(r'^(/[A-Za-z_][A-Za-z0-9_]*)+$')
_STOP = object()


class BagError(RuntimeError):
    """The bag could not be written."""


class BagIntegrityError(ValueError):
    """The bag's metadata disagrees with the messages it holds."""


def resolve_topics(topics, namespace='/'):
    """
    Resolve relative topic names against a node namespace.

    Parameters
    ----------
    topics : dict[str, str]
        Topic name (relative such as ``odom`` or absolute such as
        ``/clock``) to type name.
    namespace : str
        Node namespace, e.g. ``/quad`` (``''`` or ``'/'`` for the root).

    Returns
    -------
    dict[str, str]
        Fully resolved topic name (``/quad/odom``) to type name.

    Raises
    ------
    ValueError
        For private (``~``) names, substitutions or an invalid result.

    """
    ns = (namespace or '/').strip()
    if not ns.startswith('/'):
        ns = '/' + ns
    ns = ns.rstrip('/')
    out = {}
    for name, msgtype in topics.items():
        if name.startswith('~') or '{' in name:
            raise ValueError(f'cannot resolve {name!r} without a node name')
        full = name if name.startswith('/') else f'{ns}/{name}'
        _check_topic_name(full)
        out[full] = msgtype
    return out


def _check_topic_name(name):
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(
            f'{name!r} is not a fully resolved topic name (expected e.g. '
            f"'/quad/odom'; see resolve_topics)")


def make_qos(reliability='reliable', durability='volatile', history='keep_last',
             depth=10):
    """
    Build an offered QoS profile for the bag metadata.

    Deadline, lifespan and liveliness lease are infinite and liveliness is
    automatic, as for a default ROS 2 publisher.

    Parameters
    ----------
    reliability : str
        ``reliable`` or ``best_effort``.
    durability : str
        ``volatile`` or ``transient_local``.
    history : str
        ``keep_last``, ``keep_all`` or ``unknown`` (what the graph reports).
    depth : int
        History depth.

    Returns
    -------
    rosbags.interfaces.Qos
        The profile.

    """
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability)
    inf = _qos_time(_INFINITE_NS)
    return Qos(QosHistory[history.upper()], int(depth),
               QosReliability[reliability.upper()],
               QosDurability[durability.upper()], inf, inf,
               QosLiveliness.AUTOMATIC, inf, False)


def qos_from_rclpy(profile):
    """
    Convert an ``rclpy.qos.QoSProfile`` to the bag's QoS record.

    Parameters
    ----------
    profile : rclpy.qos.QoSProfile
        E.g. ``TopicEndpointInfo.qos_profile`` of a publisher, as returned by
        ``Node.get_publishers_info_by_topic`` (this is what rosbag2 records).

    Returns
    -------
    rosbags.interfaces.Qos
        The same profile.

    """
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability)
    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)),
               QosDurability(int(profile.durability)),
               _qos_time(profile.deadline.nanoseconds),
               _qos_time(profile.lifespan.nanoseconds),
               QosLiveliness(int(profile.liveliness)),
               _qos_time(profile.liveliness_lease_duration.nanoseconds),
               bool(profile.avoid_ros_namespace_conventions))


def offered_qos_from_graph(node, topic):
    """
    Return the QoS profiles offered by the publishers of a topic.

    Parameters
    ----------
    node : rclpy.node.Node
        Any node on the graph.
    topic : str
        Fully resolved topic name.

    Returns
    -------
    list[rosbags.interfaces.Qos]
        One profile per publisher currently known (may be empty).

    """
    return [qos_from_rclpy(info.qos_profile)
            for info in node.get_publishers_info_by_topic(topic)]


def _qos_time(nanoseconds):
    from rosbags.interfaces import QosTime
    nanoseconds = int(nanoseconds)
    return QosTime(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


def _as_qos_list(value):
    from rosbags.interfaces import Qos
    if value is None:
        return [make_qos()]
    if isinstance(value, Qos) or not isinstance(value, (list, tuple)):
        value = [value]
    return [v if isinstance(v, Qos) else qos_from_rclpy(v) for v in value]


@functools.lru_cache(maxsize=None)
def typestore():
    """
    Return the rosbags type store of ROS 2 Jazzy (cached).

    Returns
    -------
    rosbags.typesys.store.Typestore
        Store used to write schemas and to deserialize messages.

    """
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


@functools.lru_cache(maxsize=None)
def _writer_class():
    """Return a rosbags ``Writer`` writing like rosbag2 Jazzy (type hash, distro)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    try:
        from rosbags.rosbag2 import storage_mcap as sm
        base = sm.McapWriter
        channel, write_string, write_channel = (
            sm.Channel, sm.write_string, sm.write_channel)
    except (ImportError, AttributeError):  # other rosbags layout: stock storage
        base = None

    class _JazzyWriter(Writer):
        """Rosbag2 writer with the MCAP storage below and ``ros_distro: jazzy``."""

        def close(self):
            """Close, then say ``ros_distro: jazzy`` in metadata.yaml too."""
            super().close()
            text = self.metapath.read_text(encoding='utf-8')
            tmp = self.metapath.with_suffix('.yaml.tmp')
            tmp.write_text(_with_ros_distro(text), encoding='utf-8')
            tmp.replace(self.metapath)

    if base is None:
        return _JazzyWriter

    class _McapWriter(base):
        """MCAP storage writing ``topic_type_hash`` and the distro like rosbag2 Jazzy."""

        def close(self, version, metadata):
            """Close with ``ros_distro: jazzy`` in the serialized metadata record."""
            return super().close(version, _with_ros_distro(metadata))

        def add_connection(self, connection, offered_qos_profiles):
            """Add a channel with QoS profiles and RIHS01 type hash."""
            if not all(hasattr(self, a)
                       for a in ('channels', 'channel_stats', 'chunk', 'schemas')):
                return super().add_connection(connection, offered_qos_profiles)
            meta = io.BytesIO()
            write_string(meta, 'offered_qos_profiles')
            write_string(meta, offered_qos_profiles)
            write_string(meta, 'topic_type_hash')
            write_string(meta, connection.digest)
            self.channels.append(channel(
                connection.id, connection.msgtype, connection.topic,
                connection.ext.serialization_format, meta.getvalue()))
            self.channel_stats[connection.id] = 0
            write_channel(self.chunk.bio, self.channels[-1], self.schemas)

    _JazzyWriter.STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS,
                                    StoragePlugin.MCAP: _McapWriter}
    return _JazzyWriter


def _with_ros_distro(text):
    """
    Return rosbag2 metadata YAML whose ``ros_distro`` is :data:`ROS_DISTRO`.

    rosbags writes ``ros_distro: rosbags``; the one ``ros_distro`` line of
    ``metadata.yaml`` or of the MCAP record's serialized metadata is changed
    and nothing else (a text without one is returned unchanged: the bag must
    close whatever the metadata says).
    """
    return _ROS_DISTRO_RE.sub(rf'\g<1> {ROS_DISTRO}', text, count=1)


class BagRecorder:
    """
    Write serialized messages of a fixed set of topics to a new bag.

    Parameters
    ----------
    path : str or pathlib.Path
        Bag directory to create; it must not exist.
    topics : dict[str, str]
        Fully resolved topic name as on the graph (``/quad/odom``) to type
        name (``nav_msgs/msg/Odometry``); see :func:`resolve_topics`.
    offered_qos : dict[str, object], optional
        Per topic, the QoS offered by its publishers: a
        ``rosbags.interfaces.Qos``, an ``rclpy.qos.QoSProfile`` or a list of
        them (see :func:`offered_qos_from_graph`). ``ros2 bag play`` offers
        the recorded reliability and durability. Topics not given get
        :func:`make_qos` (reliable, volatile, keep last 10).

    Raises
    ------
    FileExistsError
        If ``path`` exists.
    ValueError
        For a topic name that is not fully resolved or an unknown type.

    Notes
    -----
    :meth:`write` may be called from any thread (executor callbacks); it
    queues the message and a background thread writes it. :meth:`close` is
    idempotent, may be called from any thread or from a signal handler, and
    returns once every accepted message, the MCAP summary and
    ``metadata.yaml`` are on disk. It also runs at interpreter exit. A process
    killed without running it (SIGKILL, or a signal without a handler) leaves
    no ``metadata.yaml`` and loses the messages not yet flushed (the MCAP
    chunk in memory, up to 1 MiB).

    """

    def __init__(self, path, topics, offered_qos=None):
        """Create the bag directory and start the writer thread."""
        from rosbags.rosbag2 import StoragePlugin, WriterError
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f'{self.path} exists already, not overwriting')
        if not topics:
            raise ValueError('no topic to record')
        offered_qos = dict(offered_qos or {})
        store = typestore()
        for name, msgtype in topics.items():
            _check_topic_name(name)
            if msgtype not in store.fielddefs:
                raise ValueError(f'{name}: unknown message type {msgtype!r}')
        unknown = set(offered_qos) - set(topics)
        if unknown:
            raise ValueError(f'offered_qos for topics not recorded: {sorted(unknown)}')
        qos = {name: _as_qos_list(offered_qos.get(name)) for name in topics}

        self._writer = _writer_class()(self.path, version=JAZZY_METADATA_VERSION,
                                       storage_plugin=StoragePlugin.MCAP)
        try:
            self._writer.open()
        except WriterError as exc:
            raise FileExistsError(str(exc)) from None
        try:
            self._connections = {
                name: self._writer.add_connection(
                    name, msgtype, typestore=store,
                    serialization_format=SERIALIZATION_FORMAT,
                    offered_qos_profiles=qos[name])
                for name, msgtype in topics.items()}
        except BaseException:
            self._writer.abort()
            shutil.rmtree(self.path, ignore_errors=True)
            raise
        self._topics = dict(topics)
        self._counts = dict.fromkeys(topics, 0)
        self._queue = queue.SimpleQueue()
        # Re-entrant: close() from a signal handler that interrupted write()
        # in the same thread must not deadlock. Only write() and close() take
        # it, and neither blocks while holding it.
        self._lock = threading.RLock()
        self._accepting = True
        self._error = None
        self._error_reported = False
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f'BagRecorder[{self.path.name}]')
        self._thread.start()
        atexit.register(self.close)

    @property
    def topics(self):
        """Map each recorded topic to its type name (a copy)."""
        return dict(self._topics)

    @property
    def counts(self):
        """
        Messages written to storage so far, per topic (a copy).

        Lags :meth:`write` by the queued messages until :meth:`close`
        returns; then it is exactly what the bag holds.
        """
        return dict(self._counts)

    @property
    def pending(self):
        """Approximate number of accepted messages not yet written."""
        return self._queue.qsize()

    @property
    def closed(self):
        """Whether :meth:`close` has been called (no more writes accepted)."""
        return not self._accepting

    def write(self, topic, timestamp_ns, data):
        """
        Record one serialized message.

        Parameters
        ----------
        topic : str
            One of the recorded topics (fully resolved name).
        timestamp_ns : int
            Log time, ns (the MCAP log time that ``ros2 bag play`` paces
            by): the receive time since the epoch, e.g.
            ``received_timestamp`` of the subscription's message info, or,
            recording a simulation, the ``/clock`` time in force (what
            ``ros2 bag record --use-sim-time`` writes; 0 before the first
            ``/clock``).
        data : bytes
            The CDR message as delivered by a ``raw=True`` subscription (or
            ``rclpy.serialization.serialize_message``).

        Returns
        -------
        bool
            True if the message is (or will be, by :meth:`close`) in the bag;
            False if the recorder is closed.

        Raises
        ------
        KeyError
            For a topic that is not recorded.
        ValueError
            For a negative timestamp.
        BagError
            If the storage failed earlier.

        """
        conn = self._connections.get(topic)
        if conn is None:
            raise KeyError(f'{topic!r} is not recorded (topics: {sorted(self._topics)})')
        timestamp_ns = int(timestamp_ns)
        if timestamp_ns < 0:
            raise ValueError(f'negative timestamp {timestamp_ns}')
        if self._error is not None:
            raise BagError(f'{self.path}: storage failed') from self._error
        item = [conn, timestamp_ns, bytes(data), topic, False]
        with self._lock:
            if not self._accepting:
                return False
            self._queue.put(item)
            if self._accepting:
                return True
            # close() ran in this thread (a signal handler) between the check
            # and here, and has finished: item[4] says whether the writer
            # thread got to the item before the stop mark.
            return item[4]

    def close(self):
        """
        Stop accepting messages and finalize the bag (idempotent).

        Blocks until the queued messages, the MCAP summary and
        ``metadata.yaml`` are written. Safe to call from a signal handler.

        Raises
        ------
        BagError
            Once, if the storage failed (the bag may be incomplete).

        """
        with self._lock:
            first = self._accepting
            self._accepting = False
            if first:
                self._queue.put(_STOP)
        if threading.current_thread() is not self._thread:
            self._thread.join()
        if first:
            atexit.unregister(self.close)
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise BagError(f'{self.path}: storage failed') from self._error

    def _run(self):
        """Write queued messages until the stop mark, then finalize."""
        while True:
            item = self._queue.get()
            if item is _STOP:
                break
            if self._error is not None:
                continue
            try:
                self._writer.write(item[0], item[1], item[2])
            except BaseException as exc:  # report in write()/close()
                self._error = exc
                continue
            self._counts[item[3]] += 1
            item[4] = True
        try:
            self._writer.close()
        except BaseException as exc:
            if self._error is None:
                self._error = exc
            try:
                self._writer.abort()
            except Exception:  # noqa: BLE001 - already failing
                pass

    def __enter__(self):
        """Return the recorder."""
        return self

    def __exit__(self, exc_type, exc, tb):
        """Close the recorder."""
        self.close()
        return False


def _topic_filter(topics):
    if topics is None:
        return None
    if isinstance(topics, str):
        return {topics}
    return set(topics)


def read_bag_raw(path, topics=None):
    """
    Iterate over the serialized messages of a bag.

    Parameters
    ----------
    path : str or pathlib.Path
        Bag directory.
    topics : iterable of str, optional
        Only these topics (all by default).

    Yields
    ------
    tuple
        ``(topic, timestamp_ns, data)`` with the CDR bytes as recorded, in
        log-time order (ties in file order), as ``ros2 bag play`` plays them;
        the log time of a ``quad_cbf_run`` bag is simulation time.

    Raises
    ------
    KeyError
        If a requested topic is not in the bag.

    """
    for conn, timestamp, data in _messages(path, topics):
        yield conn.topic, timestamp, bytes(data)


def _messages(path, topics):
    """Yield (connection, timestamp_ns, data) of the wanted topics, one pass."""
    from rosbags.rosbag2 import Reader
    wanted = _topic_filter(topics)
    with Reader(pathlib.Path(path)) as reader:
        conns = reader.connections
        if wanted is not None:
            missing = wanted - {c.topic for c in conns}
            if missing:
                raise KeyError(f'{path}: no topic {sorted(missing)} in the bag')
            conns = [c for c in conns if c.topic in wanted]
        yield from reader.messages(connections=conns)


def read_bag(path, topics=None):
    """
    Iterate over the messages of a bag, deserialized.

    Parameters
    ----------
    path : str or pathlib.Path
        Bag directory.
    topics : iterable of str, optional
        Only these topics (all by default).

    Yields
    ------
    tuple
        ``(topic, timestamp_ns, msg)`` in log-time order (simulation time for
        a ``quad_cbf_run`` bag: each tick's messages at their stamp), ``msg``
        a rosbags message object of the Jazzy type store (attribute access as
        in rclpy, arrays as numpy arrays).

    """
    store = typestore()
    for conn, timestamp, data in _messages(path, topics):
        yield conn.topic, timestamp, store.deserialize_cdr(data, conn.msgtype)


def topic_counts(path):
    """
    Return the per-topic message counts, checked against the messages.

    Parameters
    ----------
    path : str or pathlib.Path
        Bag directory.

    Returns
    -------
    dict[str, int]
        Topic to message count from ``metadata.yaml``.

    Raises
    ------
    BagIntegrityError
        If the metadata counts (per topic or in total) differ from the
        number of messages actually read.

    """
    from rosbags.rosbag2 import Reader
    meta = collections.defaultdict(int)
    read = collections.defaultdict(int)
    with Reader(pathlib.Path(path)) as reader:
        total = reader.message_count
        for conn in reader.connections:
            meta[conn.topic] += conn.msgcount
            read[conn.topic] += 0
        for conn, _, _ in reader.messages():
            read[conn.topic] += 1
    meta, read = dict(meta), dict(read)
    if meta != read or total != sum(read.values()):
        raise BagIntegrityError(
            f'{path}: metadata says {meta} (total {total}), messages read {read}')
    return meta


def bag_info(path):
    """
    Summarize a bag like ``ros2 bag info``.

    Parameters
    ----------
    path : str or pathlib.Path
        Bag directory.

    Returns
    -------
    dict
        ``path``, ``version``, ``storage_identifier``, ``ros_distro``,
        ``files`` (relative paths), ``size_bytes``, ``message_count``,
        ``start_ns``, ``end_ns``, ``duration_ns`` (and ``start_s``,
        ``end_s``, ``duration_s``), ``compression_format``,
        ``compression_mode`` and ``topics``: topic to a dict with ``type``,
        ``count``, ``serialization_format``, ``type_description_hash`` and
        ``offered_qos_profiles`` (list of dicts).

    """
    path = pathlib.Path(path)
    with open(path / 'metadata.yaml', encoding='utf-8') as fh:
        meta = yaml.safe_load(fh)['rosbag2_bagfile_information']
    count = int(meta['message_count'])
    start = int(meta['starting_time']['nanoseconds_since_epoch']) if count else 0
    duration = int(meta['duration']['nanoseconds']) if count else 0
    files = list(meta.get('relative_file_paths') or [])
    topics = {}
    for entry in meta['topics_with_message_count']:
        tmeta = entry['topic_metadata']
        qos = tmeta.get('offered_qos_profiles') or []
        if isinstance(qos, str):  # metadata version < 9
            qos = yaml.safe_load(qos) or []
        topics[tmeta['name']] = {
            'type': tmeta['type'],
            'count': int(entry['message_count']),
            'serialization_format': tmeta['serialization_format'],
            'type_description_hash': tmeta.get('type_description_hash', ''),
            'offered_qos_profiles': qos,
        }
    return {
        'path': str(path),
        'version': int(meta['version']),
        'storage_identifier': meta['storage_identifier'],
        'ros_distro': meta.get('ros_distro', ''),
        'files': files,
        'size_bytes': sum((path / f).stat().st_size for f in files if (path / f).exists()),
        'message_count': count,
        'start_ns': start,
        'end_ns': start + duration,
        'duration_ns': duration,
        'start_s': start * 1e-9,
        'end_s': (start + duration) * 1e-9,
        'duration_s': duration * 1e-9,
        'compression_format': meta.get('compression_format', ''),
        'compression_mode': meta.get('compression_mode', ''),
        'topics': topics,
    }
