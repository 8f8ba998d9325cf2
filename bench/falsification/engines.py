"""
What runs a campaign's trials: this process, local processes or a Dask cluster.

Whatever runs them, the trials, their seeds and the records are the same:
:func:`run_campaign` is the entry point.
"""

import functools
import hashlib
import importlib.metadata
import importlib.resources
import itertools
import multiprocessing
import os
import platform
import signal
import sys
import tempfile
import threading
import time
import uuid
import zipfile

from .draws import trial_seed
from .report import summarize
from .trial import run_trial

#: trials submitted to a Dask cluster ahead of the results (bounds the
#: scheduler's and the client's memory in campaigns of 10^5-10^6 trials)
DASK_IN_FLIGHT = 4096


def _ignore_sigint():
    """Pool initializer: Ctrl-C is the parent's to handle (it terminates)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_indexed(args):
    """Pool entry point: (index, seed, duration, solver, kind, vehicle, ...) -> (i, record)."""
    index, seed, duration_s, solver, kind, vehicle_model, options, limit = args
    rec = run_trial(seed, duration_s, solver, kind=kind,
                    vehicle_model=vehicle_model, filter_options=options,
                    limit=limit)
    rec['index'] = index
    return index, rec


def run_campaign(trials, seed, workers=None, duration_s=None, solver='dense',
                 progress=None, kind=None, dask_scheduler=None,
                 dask_timeout_s=10.0, vehicle_model='rotors', filter_options=(),
                 limit=True):
    """
    Run trials 0..trials-1 of campaign ``seed``; return (summary, records).

    Parameters
    ----------
    trials, seed : int
        Trial i runs with the seed ``trial_seed(seed, i)``.
    workers : int, optional
        Local processes (default os.cpu_count()) with the 'spawn' start
        method; <= 1 runs in this process. Ignored with ``dask_scheduler``.
    duration_s, solver, kind, vehicle_model, filter_options, limit
        As :func:`run_trial` (``limit``: the physical limit of every trial
        outside its box, :mod:`.oracle`).
    progress : callable, optional
        ``progress(done, total)``, called after every finished trial.
    dask_scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``): the
        trials run on its workers instead (see :func:`_dask_trials`).
    dask_timeout_s : float
        How long to wait for the scheduler, and for a first worker.

    Returns
    -------
    (dict, list of dict)
        The summary (:func:`summarize`) and the records, in trial order.
        Both are the same, except :data:`RUN_FIELDS` and
        :data:`RECORD_TIMING_FIELDS`, whatever runs the trials.

    Raises
    ------
    DaskCampaignError
        The Dask campaign cannot run (no scheduler, no worker, workers
        that differ from this process, a trial that killed its workers).

    """
    options = tuple(filter_options)
    jobs = [(i, trial_seed(seed, i), duration_s, solver, kind, vehicle_model,
             options, bool(limit)) for i in range(trials)]
    records = [None] * trials
    t0 = time.perf_counter()
    pool = None
    if dask_scheduler is not None:
        engine = {'kind': 'dask', 'scheduler': dask_scheduler}
        results = _dask_trials(jobs, dask_scheduler, dask_timeout_s, engine)
    else:
        workers = (os.cpu_count() or 1) if workers is None else int(workers)
        engine = {'kind': 'local', 'processes': max(1, min(workers, trials))}
        if workers <= 1 or trials <= 1:
            results = map(_run_indexed, jobs)
        else:
            pool = multiprocessing.get_context('spawn').Pool(
                min(workers, trials), initializer=_ignore_sigint)
            results = pool.imap_unordered(_run_indexed, jobs, chunksize=1)
    try:
        for done, (i, rec) in enumerate(results, 1):
            records[i] = rec
            if progress is not None:
                progress(done, trials)
    except BaseException:
        if pool is not None:           # Ctrl-C or a failed trial: stop now
            pool.terminate()
            pool.join()
            pool = None
        raise
    finally:
        if hasattr(results, 'close'):  # the Dask generator: cancel, close
            results.close()
        if pool is not None:
            pool.close()
            pool.join()
    elapsed = time.perf_counter() - t0
    if dask_scheduler is not None:
        workers = engine.get('threads', 0)
    summary = summarize(records, seed, workers, elapsed, duration_s, solver,
                        engine)
    return summary, records


# -- campaigns on a Dask cluster ------------------------------------------
class DaskCampaignError(RuntimeError):
    """A campaign cannot run on the Dask cluster (the message says why)."""


class WorkerMismatch(DaskCampaignError):
    """A Dask worker runs other code or library versions than the client."""


@functools.lru_cache(maxsize=None)
def fingerprint():
    """
    Return what a trial's result depends on besides its arguments.

    Returns
    -------
    dict
        Python (major.minor) and machine architecture, the versions of
        numpy, scipy, osqp and daqp, and SHA-256 digests (16 hex digits) of
        the campaign's code (the modules of this package, under the key
        'falsify.py') and of the sources of ``quad_cbf_ros.core`` (its
        subpackages' too). A Dask worker runs a trial only if its
        fingerprint equals the client's.

    """
    import quad_cbf_ros.core as core

    def digest(sources):
        h = hashlib.sha256()
        for name, data in sources:
            h.update(name.encode())
            h.update(hashlib.sha256(data).digest())
        return h.hexdigest()[:16]

    core_dir = os.path.dirname(os.path.abspath(core.__file__))
    core_files = sorted(os.path.join(folder, name)
                        for folder, _, names in os.walk(core_dir)
                        for name in names if name.endswith('.py'))
    core_sources = []
    for path in core_files:
        with open(path, 'rb') as fh:
            core_sources.append((os.path.relpath(path, core_dir), fh.read()))
    out = {'python': '.'.join(platform.python_version_tuple()[:2]),
           'machine': platform.machine()}
    for name in ('numpy', 'scipy', 'osqp', 'daqp'):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out['falsify.py'] = digest(_package_sources())
    out['quad_cbf_ros.core'] = digest(core_sources)
    return out


def _package_sources():
    """
    Return ((file name, bytes), ...): the modules of this package, by name.

    Read through the package's loader: from ``bench/falsification/`` here,
    from the zip :func:`_upload_package` sent on a Dask worker.
    """
    return tuple(sorted((entry.name, entry.read_bytes())
                        for entry in importlib.resources.files(__package__).iterdir()
                        if entry.name.endswith('.py') and entry.is_file()))


def _run_on_worker(job, expected):
    """
    Dask task: check the worker's :func:`fingerprint`, then run the trial.

    Raises :class:`WorkerMismatch` (no retry: it would fail again) naming
    the worker and what differs from the client.
    """
    mine = fingerprint()
    if mine != expected:
        try:
            from distributed import get_worker
            where = get_worker().address
        except (ImportError, ValueError):
            where = platform.node()
        raise WorkerMismatch(_mismatch(where, expected, mine))
    return _run_indexed(job)


def _mismatch(worker, expected, theirs):
    """Return the message: how ``worker``'s fingerprint differs."""
    diff = ', '.join(f'{key}: client {expected.get(key)!r}, worker '
                     f'{theirs.get(key)!r}'
                     for key in sorted(set(theirs) | set(expected))
                     if theirs.get(key) != expected.get(key))
    return (f'worker {worker} differs from the client ({diff}); run every '
            'worker from the same checkout and venv as the client')


def _upload_package(client):
    """
    Make this package importable on the cluster: upload it as a zip.

    The tasks name functions of this package's modules, which the workers
    (and the scheduler) import from the zip ``Client.upload_file`` puts on
    their ``sys.path``, and on workers that join later. Each upload is a
    new file (the code's digest and a random token), put first on
    ``sys.path``: a worker of a long-lived cluster imports the latest
    campaign's code, not an earlier one's (see ``__init__.py`` for the
    modules already imported).
    """
    name = f"{__package__}-{fingerprint()['falsify.py']}-{uuid.uuid4().hex[:8]}.zip"
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, name)
        with zipfile.ZipFile(path, 'w') as zf:
            for module, data in _package_sources():
                zf.writestr(f'{__package__}/{module}', data)
        client.upload_file(path)


def _dask_trials(jobs, address, timeout_s, engine):
    """
    Run ``jobs`` on the Dask cluster at ``address``; yield (index, record).

    Connects to the scheduler (``timeout_s``), waits up to ``timeout_s``
    for a first worker, uploads this package to the workers (and to those
    that join later, see :func:`_upload_package`), then keeps up to
    :data:`DASK_IN_FLIGHT` trials submitted, one task per trial, and yields
    each as it finishes. Every task checks
    that its worker's :func:`fingerprint` is the client's. A worker that
    dies loses only its running trials: the scheduler runs them again
    elsewhere (a trial that killed ``distributed.scheduler.allowed-failures``
    + 1 workers stops the campaign). Closing the generator (the end,
    Ctrl-C, an error) cancels what is still pending and closes the client.
    ``engine`` receives the number of workers and threads at the start.
    """
    try:
        from distributed import as_completed, Client, KilledWorker
    except ImportError as exc:
        raise DaskCampaignError(
            f'--dask-scheduler needs dask.distributed ({exc}); install '
            'requirements-bench.txt') from None
    from distributed.comm.addressing import get_address_host_port
    try:                               # a bad address, before any client
        get_address_host_port(address)
    except ValueError as exc:
        raise DaskCampaignError(f'bad Dask scheduler address {address!r}: '
                                f'{exc}') from None
    except NotImplementedError:        # a scheme without host:port
        pass
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise DaskCampaignError(f'cannot reach the Dask scheduler at '
                                f'{address}: {exc}') from None
    pending = {}
    interrupted = []
    restore = None
    if threading.current_thread() is threading.main_thread():
        restore = signal.signal(signal.SIGINT,
                                lambda signum, frame: interrupted.append(signum))
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise DaskCampaignError(f'no Dask worker joined the scheduler at '
                                    f'{address} within {timeout_s:g} s '
                                    f'({exc})') from None
        nthreads = client.nthreads()
        engine['workers'] = len(nthreads)
        engine['threads'] = sum(nthreads.values())
        if max(nthreads.values()) > 1:
            print('falsify.py: note: workers with several threads run trials '
                  'side by side in one process (one core, the GIL); start '
                  'them with --nthreads 1 --nworkers N', file=sys.stderr)
        try:
            _upload_package(client)
            fingerprints = client.run(fingerprint)
        except Exception as exc:  # noqa: BLE001 - the worker's error, named
            raise DaskCampaignError(
                'the Dask scheduler or workers cannot import '
                f'{os.path.dirname(os.path.abspath(__file__))} '
                f'({type(exc).__name__}: {exc}); start the scheduler and every '
                'worker from the same checkout and venv as the client, with '
                'PYTHONPATH=<checkout>') from None
        expected = fingerprint()
        for worker, theirs in sorted(fingerprints.items()):
            if theirs != expected:
                raise DaskCampaignError(_mismatch(worker, expected, theirs))
        token = uuid.uuid4().hex[:8]
        todo = iter(jobs)
        done = as_completed(loop=client.loop)

        def submit(job):
            fut = client.submit(_run_on_worker, job, expected,
                                key=f'falsify-{token}-{job[0]}', pure=False)
            pending[fut.key] = (fut, job)
            done.add(fut)

        for job in itertools.islice(todo, DASK_IN_FLIGHT):
            submit(job)
        while pending:
            # Ctrl-C is taken here, between results: raised anywhere else
            # (inside distributed's own waits) it was seen to be swallowed,
            # the campaign going on
            if interrupted:
                raise KeyboardInterrupt
            batch = done.next_batch(block=False)
            if not batch:
                time.sleep(0.02)
                continue
            for fut in batch:
                yield from _dask_result(fut, pending, todo, submit,
                                        KilledWorker)
                if interrupted:
                    raise KeyboardInterrupt
    finally:
        if restore is not None:
            signal.signal(signal.SIGINT, restore)
        if pending:
            client.cancel([fut for fut, _ in pending.values()], force=True)
        client.close()


def _dask_result(fut, pending, todo, submit, killed):
    """Yield the (index, record) of a finished trial; submit the next one."""
    _, job = pending.pop(fut.key)
    try:
        index, record = fut.result()
    except killed as exc:
        raise DaskCampaignError(
            f'trial {job[0]} (seed {job[1]}) killed the workers that '
            f'ran it ({exc}); replay it here with --replay '
            f'{job[1]}') from None
    except DaskCampaignError as exc:  # WorkerMismatch: its message alone
        raise DaskCampaignError(str(exc)) from None
    for nxt in itertools.islice(todo, 1):
        submit(nxt)
    yield index, record
