"""The sweep engine: independent jobs on a Dask cluster, each result appended to ``runs.jsonl``.

A sweep is a list of :class:`Job` (a key, a seed, a policy and JSON-serialisable settings) and a
job function ``fn(job) -> {"outcome": str, "metrics": dict}`` that must be a pure function of the
job: the same job gives the same record whatever the worker, the number of workers or the order
in which jobs finish. :func:`run_jobs` sends the jobs that are not yet in ``OUT/runs.jsonl`` to a
Dask cluster (``dask.distributed``) and appends each record to that file the moment its job
finishes (one JSON object per line, flushed and synced), so rerunning the same command resumes: a
job already recorded is not run again. A job that raises is recorded with ``outcome`` ``"error"``
and its message, and the sweep goes on. A job lost with its worker (the process died, or the
cluster could not run the function) is recorded as an error too, with ``lost`` true, and is run
again by the next rerun. One sweep at a time writes a folder (it holds ``OUT/.runs.lock``; a
second one is refused with a ValueError instead of losing runs).

Where the jobs run (:class:`EngineSettings`, flags from :func:`add_engine_flags`; the flags
``--restart`` and ``--summary-only`` are :func:`add_resume_flags`):

- by default a ``LocalCluster`` of ``--workers`` processes (one thread each) on this machine. Its
  scheduler, nannies and workers listen on 127.0.0.1 only, the dashboards are off and HTTP serves
  a health check only, so nothing on the network can reach it (a Dask scheduler runs whatever its
  clients send it);
- ``--scheduler tcp://HOST:PORT``: an existing cluster (``dask scheduler`` and ``dask worker``
  processes with this project installed). Plain TCP is unauthenticated and unencrypted: only on a
  trusted network;
- ``--scheduler tls://HOST:PORT`` with ``--tls-ca-file``, ``--tls-cert`` and ``--tls-key``: a
  cluster that requires TLS (``distributed.security.Security``, encryption required).

Worker processes run one job at a time with one thread for OpenMP, BLAS and OpenCV (set before
numpy is imported in a worker: Dask's nanny sets ``OMP_NUM_THREADS`` and the like when it spawns
the worker process, and :func:`_limit_threads` repeats it for workers started otherwise).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

RUNS_FILE = "runs.jsonl"
_THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)


@dataclass(frozen=True)
class Job:
    """One unit of a sweep; with the job function, everything its result depends on."""

    key: str  # unique within the sweep, e.g. "gap/0003/detector"
    seed: int  # [-] the job's random seed
    policy: str  # what is being evaluated (a sweep's column)
    settings: dict = field(default_factory=dict)  # JSON-serialisable, logged with the result

    def __post_init__(self) -> None:
        if not isinstance(self.key, str) or not self.key:
            raise ValueError(f"Job key must be a non-empty string, got {self.key!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"Job seed must be a non-negative integer, got {self.seed!r}")
        try:
            json.dumps(self.settings, allow_nan=False)
        except (TypeError, ValueError) as error:
            raise ValueError(f"Job {self.key!r} settings must be plain JSON: {error}") from None


@dataclass(frozen=True)
class EngineSettings:
    """Where a sweep's jobs run."""

    workers: int = os.cpu_count() or 1  # [-] local worker processes (ignored with a scheduler)
    scheduler: str | None = None  # address of an existing cluster, tcp://... or tls://...
    tls_ca_file: Path | None = None  # CA certificate the scheduler's certificate is checked with
    tls_cert: Path | None = None  # this client's certificate
    tls_key: Path | None = None  # this client's private key

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"--workers must be an integer >= 1, got {self.workers!r}")
        tls = (self.tls_ca_file, self.tls_cert, self.tls_key)
        if self.scheduler is None:
            if any(t is not None for t in tls):
                raise ValueError(
                    "--tls-ca-file, --tls-cert and --tls-key need --scheduler tls://..."
                )
            return
        scheme = self.scheduler.split("://", 1)[0] if "://" in self.scheduler else ""
        if scheme not in ("tcp", "tls"):
            raise ValueError(
                f"--scheduler must be tcp://HOST:PORT or tls://HOST:PORT, got {self.scheduler!r}"
            )
        if scheme == "tcp" and any(t is not None for t in tls):
            raise ValueError(f"TLS files given but the scheduler is plain {self.scheduler!r}")
        if scheme == "tls":
            names = ("--tls-ca-file", "--tls-cert", "--tls-key")
            missing = [n for n, t in zip(names, tls, strict=True) if t is None]
            if missing:
                raise ValueError(f"a tls:// scheduler needs {', '.join(missing)}")
            for n, t in zip(names, tls, strict=True):
                if not Path(t).is_file():
                    raise ValueError(f"{n}: no such file {t}")


def add_engine_flags(ap) -> None:
    """The engine's flags on an ``argparse.ArgumentParser``."""
    g = ap.add_argument_group("where the jobs run (Dask)")
    g.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="local worker processes, on 127.0.0.1 only "
        "(default: the number of cores, %(default)s)",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="send the jobs to an existing Dask scheduler instead, tcp://HOST:PORT (trusted "
        "network only) or tls://HOST:PORT",
    )
    g.add_argument("--tls-ca-file", type=Path, metavar="PEM", help="CA certificate (tls://)")
    g.add_argument("--tls-cert", type=Path, metavar="PEM", help="client certificate (tls://)")
    g.add_argument("--tls-key", type=Path, metavar="PEM", help="client private key (tls://)")


def engine_from_args(args) -> EngineSettings:
    """:class:`EngineSettings` from parsed flags (ValueError on a bad combination)."""
    return EngineSettings(
        workers=args.workers,
        scheduler=args.scheduler,
        tls_ca_file=args.tls_ca_file,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
    )


def add_resume_flags(ap, *, summary: str) -> None:
    """``--restart`` and ``--summary-only``, the sweep commands' flags about ``OUT/runs.jsonl``.

    ``summary``: what ``--summary-only`` writes, e.g. ``"the summary and curves"``. The command
    refuses the two together (:func:`check_resume_flags`).
    """
    g = ap.add_argument_group(f"resuming (OUT/{RUNS_FILE})")
    g.add_argument(
        "--restart", action="store_true", help=f"discard OUT/{RUNS_FILE} and run every job again"
    )
    g.add_argument(
        "--summary-only",
        action="store_true",
        help=f"run nothing: write {summary} of the runs in OUT/{RUNS_FILE} so far (safe beside a "
        "running sweep: the file is only read)",
    )


def check_resume_flags(args) -> None:
    """ValueError when the flags of :func:`add_resume_flags` are both given."""
    if args.restart and args.summary_only:
        raise ValueError("--summary-only and --restart exclude each other")


@contextlib.contextmanager
def open_client(engine: EngineSettings) -> Iterator:
    """A ``distributed.Client`` on the engine's cluster (default: a new local one), closed after."""
    from distributed import Client, LocalCluster

    if engine.scheduler is not None:
        security = None
        if engine.scheduler.startswith("tls://"):
            from distributed.security import Security

            security = Security(
                tls_ca_file=str(engine.tls_ca_file),
                tls_client_cert=str(engine.tls_cert),
                tls_client_key=str(engine.tls_key),
                require_encryption=True,
            )
        with Client(engine.scheduler, security=security) as client:
            yield client
        return
    import dask

    threads = {name: "1" for name in _THREAD_VARIABLES}
    health_only = {  # no dashboard, no cluster info pages: a health check is all HTTP serves
        "distributed.scheduler.http.routes": ["distributed.http.health"],
        "distributed.worker.http.routes": ["distributed.http.health"],
    }
    with (
        dask.config.set(health_only),
        LocalCluster(
            n_workers=engine.workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            worker_dashboard_address=None,
            # No dashboard; the scheduler's health route on loopback, any free port.
            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
            env=threads,
            silence_logs=40,  # logging.ERROR
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def _limit_threads() -> None:
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    import cv2

    cv2.setNumThreads(1)


def _plain(value):
    """JSON-safe copy: tuples to lists, numpy to Python, NaN to None, infinities to "inf"."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def source_hash(root: Path) -> str:
    """12 hex digits of the SHA-256 of the Python sources of robots, control, divergence and
    experiments under ``root`` (file names and contents)."""
    digest = hashlib.sha256()
    for package in ("robots", "control", "divergence", "experiments"):
        for path in sorted((Path(root) / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """:func:`source_hash` of the code this process runs: records made by different code differ."""
    return source_hash(Path(__file__).resolve().parents[1])


_WORKER = None  # this process's warm rig (robots.worker.Worker), made at its first job


def warm_worker():
    """One warm rig per Dask worker process, kept across its jobs (results are bit-identical to
    a fresh client's: tests/test_worker.py); None outside a Dask worker (a rig per job)."""
    global _WORKER
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return None
    if _WORKER is None:
        import atexit

        from robots.worker import Worker

        _WORKER = Worker()
        atexit.register(_WORKER.close)
    return _WORKER


def execute(fn: Callable[[Job], dict], job: Job) -> dict:
    """Run one job where it is called; its record (an exception becomes an ``error`` record)."""
    _limit_threads()
    started = time.perf_counter()
    error = None
    try:
        result = fn(job)
        outcome, metrics = str(result["outcome"]), _plain(result.get("metrics", {}))
    except Exception as exc:  # recorded and counted, the sweep goes on
        outcome, metrics, error = "error", {}, f"{type(exc).__name__}: {exc}"
    return {
        "key": job.key,
        "seed": job.seed,
        "policy": job.policy,
        "settings": job.settings,
        "outcome": outcome,
        "metrics": metrics,
        "error": error,
        "duration_s": time.perf_counter() - started,
        "code_version": code_version(),
        "lost": False,
    }


def execute_group(fn: Callable[[Job], dict], jobs: list[Job]) -> list[dict]:
    """:func:`execute` each job in turn, in one task."""
    return [execute(fn, job) for job in jobs]


def read_runs(path: Path, *, repair: bool = True) -> list[dict]:
    """The records in a ``runs.jsonl`` (missing file: none).

    A last line without its newline is what a kill during the write leaves: it is dropped (and,
    with ``repair``, cut from the file, atomically; without, the file is only read, which is what
    a reader beside a running sweep must do). Any other line that is not a JSON object raises
    ValueError.
    """
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")
    tail = lines.pop()  # "" when the file ends with a newline
    records = []
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            raise ValueError(f"{path}:{number} is not a JSON record: {line[:80]!r}") from None
        if not isinstance(record, dict) or "key" not in record:
            raise ValueError(f"{path}:{number} is not a run record (no 'key'): {line[:80]!r}")
        records.append(record)
    if tail and repair:
        from experiments._harness import _replace_atomically

        _replace_atomically(path, "".join(line + "\n" for line in lines).encode())
    return records


def recorded_runs(out_dir: Path, jobs: Sequence[Job]) -> list[dict]:
    """The records of ``jobs`` in ``out_dir/runs.jsonl`` so far, in job order (``--summary-only``).

    The file is only read (safe beside a running sweep). Lost runs, and records whose seed,
    policy or settings are not the job's, are left out; of a key recorded twice, the first.
    """
    by_key = {job.key: job for job in jobs}
    done: dict[str, dict] = {}
    for r in read_runs(Path(out_dir) / RUNS_FILE, repair=False):
        job = by_key.get(r["key"])
        if job is None or r.get("lost") or not _same_job(r, job):
            continue
        done.setdefault(r["key"], r)
    return [done[job.key] for job in jobs if job.key in done]


def _append(handle, record: dict) -> None:
    handle.write(json.dumps(record, allow_nan=False, sort_keys=True) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


def _same_job(record: dict, job: Job) -> bool:
    plain = json.loads(json.dumps(job.settings))
    return (record["seed"], record["policy"], record["settings"]) == (job.seed, job.policy, plain)


def run_jobs(
    fn: Callable[[Job], dict],
    jobs: Sequence[Job],
    out_dir: Path,
    *,
    engine: EngineSettings | None = None,
    client=None,
    progress: bool | None = None,
    desc: str = "sweep",
    group: Callable[[Job], str] | None = None,
) -> list[dict]:
    """Run every job not yet in ``out_dir/runs.jsonl``; return all the jobs' records in job order.

    Parameters
    ----------
    fn : callable
        ``fn(job) -> {"outcome": str, "metrics": dict}``, importable or picklable by value on the
        workers; a pure function of the job.
    jobs : sequence of Job
        Unique keys. A key already recorded with other seed, policy or settings is a ValueError
        (the folder belongs to another sweep).
    out_dir : Path
        Folder of ``runs.jsonl`` (created if needed).
    engine : EngineSettings, optional
        Where to run (default: a local cluster on every core). Ignored if ``client`` is given.
    client : distributed.Client, optional
        An open client to use instead of opening one.
    progress : bool, optional
        Show a progress bar (rate, time left); default when stderr is a terminal.
    group : callable, optional
        ``group(job) -> str``: jobs with the same group run one after the other in one task on
        one worker (for example every policy of one layout, so a warm rig keeps its scene); their
        records are appended when the group's task ends. Default: every job its own task.

    Returns
    -------
    list of dict
        One record per job (key, seed, settings, policy, outcome, metrics, error, duration_s,
        code_version).
    """
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("job keys must be unique")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _only_writer(out_dir):
        return _run_jobs(fn, jobs, out_dir, engine, client, progress, desc, group)


@contextlib.contextmanager
def _only_writer(out_dir: Path) -> Iterator[None]:
    """Hold OUT/.runs.lock: two sweeps writing one runs.jsonl would lose runs (ValueError)."""
    import fcntl

    with (out_dir / ".runs.lock").open("a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(
                f"another sweep is writing to {out_dir} (it holds {out_dir / '.runs.lock'}); "
                "wait for it to end, or use another --out"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _run_jobs(fn, jobs, out_dir, engine, client, progress, desc, group) -> list[dict]:
    keys = [job.key for job in jobs]
    path = out_dir / RUNS_FILE
    by_key = {job.key: job for job in jobs}
    done: dict[str, dict] = {}
    for record in read_runs(path):
        job = by_key.get(record["key"])
        if job is None:
            continue
        if not _same_job(record, job):
            raise ValueError(
                f"{path} holds run {record['key']!r} with other settings than this sweep's: "
                "use another --out, or remove that file to start again"
            )
        if not record.get("lost"):
            done.setdefault(record["key"], record)
    todo = [job for job in jobs if job.key not in done]
    show = sys.stderr.isatty() if progress is None else progress
    if todo:
        with contextlib.ExitStack() as stack:
            if client is None:
                client = stack.enter_context(open_client(engine or EngineSettings()))
            handle = stack.enter_context(path.open("a"))
            bar = None
            if show:
                from tqdm import tqdm

                bar = stack.enter_context(
                    tqdm(total=len(jobs), initial=len(done), desc=desc, unit="run")
                )
            from distributed import as_completed

            groups: dict[str, list[Job]] = {}
            for job in todo:
                groups.setdefault(job.key if group is None else str(group(job)), []).append(job)
            futures = [client.submit(execute_group, fn, g, pure=False) for g in groups.values()]
            owner = {f.key: g for f, g in zip(futures, groups.values(), strict=True)}
            for future in as_completed(futures):
                members = owner[future.key]
                try:
                    records = future.result()
                except Exception as exc:  # the jobs never ran to their end on a worker
                    records = [
                        {
                            **execute(_raise, job),
                            "error": f"{type(exc).__name__}: {exc}",
                            "lost": True,
                        }
                        for job in members
                    ]
                for record in records:
                    record["appended_utc"] = time.time()  # [s] since the epoch, when written
                    _append(handle, record)
                    done[record["key"]] = record
                future.release()
                if bar is not None:
                    bar.update(len(records))
    return [done[key] for key in keys]


def _raise(job: Job) -> dict:
    raise RuntimeError(f"job {job.key} was lost with its worker")


def summary_key(record: dict) -> dict:
    """A record without its timing: what must be identical between two runs of a sweep."""
    return {k: v for k, v in record.items() if k not in ("duration_s", "appended_utc")}
