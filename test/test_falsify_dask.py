"""
Falsification campaigns on a Dask cluster (bench/falsify.py --dask-scheduler).

A scheduler and two single-threaded workers are started as processes on
127.0.0.1 only, the way the README starts them; the campaign's summary and
records must equal a local run's except the fields that say where and how
fast it ran.
"""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

pytest.importorskip('distributed')

from distributed import Client  # noqa: E402, I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, 'bench')
FALSIFY = os.path.join(BENCH, 'falsify.py')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import engines  # noqa: E402, I100
import falsify  # noqa: E402

SEED = 11
TRIALS = 8
DURATION_S = 0.5
START_TIMEOUT_S = 60.0


def _env(tmp):
    """Environment of the cluster and campaign processes: this checkout."""
    path = [ROOT] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep)
                     if p]
    return dict(os.environ, PYTHONPATH=os.pathsep.join(path),
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                DASK_TEMPORARY_DIRECTORY=str(tmp))


def _descendants(pid):
    """Return pid and the pids of all its descendants (Linux /proc)."""
    out = [pid]
    try:
        with open(f'/proc/{pid}/task/{pid}/children', encoding='ascii') as fh:
            kids = fh.read().split()
    except OSError:
        kids = []
    for kid in kids:
        out += _descendants(int(kid))
    return out


def _listening(pids):
    """Return the (address, port) of every TCP socket the pids listen on."""
    inodes = set()
    for pid in pids:
        try:
            fds = os.listdir(f'/proc/{pid}/fd')
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f'/proc/{pid}/fd/{fd}')
            except OSError:
                continue
            m = re.fullmatch(r'socket:\[(\d+)\]', target)
            if m:
                inodes.add(m.group(1))
    found = []
    for table, width in (('/proc/net/tcp', 8), ('/proc/net/tcp6', 32)):
        try:
            with open(table, encoding='ascii') as fh:
                rows = fh.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            local, state, inode = cols[1], cols[3], cols[9]
            if state != '0A' or inode not in inodes:       # 0A: LISTEN
                continue
            host, port = local.split(':')
            raw = bytes.fromhex(host)
            # /proc prints the address as 32-bit words in host byte order
            raw = b''.join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
            family = socket.AF_INET if width == 8 else socket.AF_INET6
            found.append((socket.inet_ntop(family, raw), int(port, 16)))
    return found


def _stop(proc):
    """Stop a process group this module started: SIGTERM, then SIGKILL."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


@pytest.fixture(scope='module')
def cluster(tmp_path_factory):
    """Start ``dask scheduler`` and ``dask worker`` (2 x 1 thread) on loopback."""
    tmp = tmp_path_factory.mktemp('dask')
    env = _env(tmp)
    sched_file = tmp / 'scheduler.json'
    log = open(tmp / 'cluster.log', 'w', encoding='utf-8')
    # --no-dashboard still serves HTTP (health, metrics) on the dashboard
    # address, by default on every interface: bind it to loopback too
    sched = subprocess.Popen(
        [sys.executable, '-m', 'dask', 'scheduler', '--host', '127.0.0.1',
         '--port', '0', '--no-dashboard', '--dashboard-address', '127.0.0.1:0',
         '--scheduler-file', str(sched_file)],
        env=env, cwd=tmp, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True)
    procs = [sched]
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not sched_file.exists() or not sched_file.stat().st_size:
            assert sched.poll() is None, 'the scheduler exited'
            assert time.monotonic() < deadline, 'no scheduler file'
            time.sleep(0.1)
        time.sleep(0.2)                    # the file is written in one go
        address = json.loads(sched_file.read_text())['address']
        workers = subprocess.Popen(
            [sys.executable, '-m', 'dask', 'worker', address,
             '--host', '127.0.0.1', '--nworkers', '2', '--nthreads', '1',
             '--no-dashboard', '--dashboard-address', '127.0.0.1:0',
             '--local-directory', str(tmp / 'workers')],
            env=env, cwd=tmp, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
        procs.append(workers)
        with Client(address, timeout=START_TIMEOUT_S,
                    set_as_default=False) as client:
            client.wait_for_workers(2, timeout=START_TIMEOUT_S)
        yield {'address': address, 'procs': procs, 'env': env, 'tmp': tmp}
    finally:
        for proc in reversed(procs):
            _stop(proc)
        log.close()


@pytest.fixture(scope='module')
def local_run():
    """Run the same campaign in this process: the reference."""
    return falsify.run_campaign(TRIALS, SEED, workers=1, duration_s=DURATION_S)


def _what_it_found(summary, records):
    """Drop the fields that say where and how fast the campaign ran."""
    return ({k: v for k, v in summary.items() if k not in falsify.RUN_FIELDS},
            [{k: v for k, v in r.items() if k not in falsify.RECORD_TIMING_FIELDS}
             for r in records])


def _wait_for_workers(address, n):
    with Client(address, timeout=START_TIMEOUT_S, set_as_default=False) as client:
        client.wait_for_workers(n, timeout=START_TIMEOUT_S)


@pytest.mark.slow
def test_cluster_listens_on_loopback_only(cluster):
    pids = [p for proc in cluster['procs'] for p in _descendants(proc.pid)]
    found = _listening(pids)
    assert len(found) >= 3, found          # scheduler, 2 workers, nannies
    assert {host for host, _ in found} == {'127.0.0.1'}, found


@pytest.mark.slow
def test_dask_campaign_equals_the_local_one(cluster, tmp_path):
    args = ['--trials', str(TRIALS), '--seed', str(SEED),
            '--duration-s', str(DURATION_S)]
    runs = {}
    for name, extra in (('local', ['--workers', '1']),
                        ('dask', ['--dask-scheduler', cluster['address']])):
        path = tmp_path / f'{name}.json'
        proc = subprocess.run([sys.executable, FALSIFY, *args, *extra,
                               '--json', str(path)],
                              env=cluster['env'], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        runs[name] = (json.loads(path.read_text()), proc)
    local, dask = runs['local'][0], runs['dask'][0]
    assert dask['summary']['engine'] == {
        'kind': 'dask', 'scheduler': cluster['address'], 'workers': 2,
        'threads': 2}
    assert dask['summary']['workers'] == 2
    assert local['summary']['engine']['kind'] == 'local'
    assert [r['index'] for r in dask['trials']] == list(range(TRIALS))
    assert [r['seed'] for r in dask['trials']] == [
        falsify.trial_seed(SEED, i) for i in range(TRIALS)]
    assert _what_it_found(dask['summary'], dask['trials']) == \
        _what_it_found(local['summary'], local['trials'])
    # the trials differ from each other: the comparison is not vacuous
    assert len({json.dumps(r['initial_state']) for r in dask['trials']}) == TRIALS
    # progress as the trials finish, and where they ran
    stderr = runs['dask'][1].stderr
    assert f'  {TRIALS}/{TRIALS} trials' in stderr
    assert 'Traceback' not in stderr
    assert f"on the Dask cluster at {cluster['address']}" in runs['dask'][1].stdout


@pytest.mark.slow
def test_a_worker_that_dies_loses_no_trial(cluster, local_run):
    address = cluster['address']
    _wait_for_workers(address, 2)
    killed = {}
    with Client(address, timeout=START_TIMEOUT_S, set_as_default=False) as client:
        pids = client.run(os.getpid)

        def kill_a_busy_worker(done, total):
            if killed:
                return
            busy = {w: keys for w, keys in client.processing().items() if keys}
            if not busy:                   # the last trials are running
                return
            worker = sorted(busy)[0]
            os.kill(pids[worker], signal.SIGKILL)
            killed.update(worker=worker, pid=pids[worker],
                          keys=list(busy[worker]), done=done)

        summary, records = falsify.run_campaign(
            TRIALS, SEED, duration_s=DURATION_S, progress=kill_a_busy_worker,
            dask_scheduler=address)
    assert killed and killed['done'] < TRIALS, killed
    with pytest.raises(ProcessLookupError):
        os.kill(killed['pid'], 0)
    # the trials that were on the dead worker ran again elsewhere
    lost = sorted(int(str(key).rsplit('-', 1)[1]) for key in killed['keys'])
    assert lost and all(records[i]['index'] == i for i in lost)
    assert _what_it_found(summary, records) == _what_it_found(*local_run)
    _wait_for_workers(address, 2)          # the nanny restarts it


@pytest.mark.slow
def test_interrupt_cancels_the_pending_trials(cluster):
    address = cluster['address']
    _wait_for_workers(address, 2)
    with Client(address, timeout=START_TIMEOUT_S, set_as_default=False) as client:
        def tasks():
            return client.run_on_scheduler(
                lambda dask_scheduler: len(dask_scheduler.tasks))

        assert tasks() == 0
        proc = subprocess.Popen(
            [sys.executable, FALSIFY, '--trials', '500', '--seed', '3',
             '--duration-s', str(DURATION_S), '--dask-scheduler', address],
            env=cluster['env'], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while tasks() < 100:           # the campaign's trials are queued
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline
                time.sleep(0.1)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 130, err
        assert 'interrupted' in err and 'Traceback' not in err, err
        deadline = time.monotonic() + 30.0
        while tasks() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert tasks() == 0


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    with socket.socket() as sock:          # a free port on loopback
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, FALSIFY, '--trials', '2', '--dask-scheduler',
         f'tcp://127.0.0.1:{port}', '--dask-timeout', '1'],
        env=_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f'cannot reach the Dask scheduler at tcp://127.0.0.1:{port}' in proc.stderr
    assert 'Traceback' not in proc.stderr and 'Exception' not in proc.stderr
    assert time.monotonic() - t0 < 30.0
    bad = subprocess.run([sys.executable, FALSIFY, '--dask-scheduler', 'tcp://x'],
                         env=_env(tmp_path), capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and 'bad Dask scheduler address' in bad.stderr
    assert 'Traceback' not in bad.stderr


def test_a_worker_with_other_code_or_versions_is_refused():
    job = (0, falsify.trial_seed(SEED, 0), 0.05, 'osqp', None, 'rotors', (), False)
    index, rec = engines._run_on_worker(job, engines.fingerprint())
    assert index == 0 and rec['seed'] == job[1] and rec['control_steps'] == 10
    other = dict(engines.fingerprint(), numpy='0.0.0')
    other['quad_cbf_ros.core'] = '0' * 16
    with pytest.raises(engines.WorkerMismatch) as err:
        engines._run_on_worker(job, other)
    msg = str(err.value)
    assert "numpy: client '0.0.0', worker" in msg
    assert 'quad_cbf_ros.core' in msg and 'scipy' not in msg


def test_fingerprint_covers_the_code_and_the_numerics():
    fp = engines.fingerprint()
    assert set(fp) == {'python', 'machine', 'numpy', 'scipy', 'osqp', 'daqp',
                       'falsify.py', 'quad_cbf_ros.core'}
    assert all(fp.values()), fp
    assert re.fullmatch(r'[0-9a-f]{16}', fp['quad_cbf_ros.core'])


def _pins(name):
    pins = {}
    with open(os.path.join(ROOT, name), encoding='utf-8') as fh:
        for line in fh:
            m = re.fullmatch(r'([A-Za-z0-9_.-]+)==(\S+)', line.split('#')[0].strip())
            if m:
                pins[m.group(1).lower()] = m.group(2)
    return pins


def test_bench_and_test_requirements_pin_dask_alike():
    bench, tests = _pins('requirements-bench.txt'), _pins('requirements-test.txt')
    for name in ('cvxpy', 'clarabel', 'dask', 'distributed'):
        assert name in bench
    assert bench['dask'] == bench['distributed']
    for name in set(bench) & set(tests):
        assert bench[name] == tests[name], name
    assert {'dask', 'distributed'} <= set(tests)
