"""The sweep engine (experiments._sweep) on real Dask clusters: local, a localhost scheduler, TLS.

The job functions here are cheap and pure: a record is a function of the job's seed only, so the
expected records are known without the engine (computed by calling the function directly).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest

from experiments import _sweep
from experiments._sweep import EngineSettings, Job, read_runs, run_jobs, summary_key

REPO = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name("dask")


def noisy_job(job: Job) -> dict:
    """Pure: a few floats from the job's seed, and a failure for seed 13."""
    if job.seed == 13:
        raise ValueError("image motion too fast")
    values = np.random.default_rng(job.seed).normal(size=3)
    return {"outcome": "success" if values[0] > 0 else "failure", "metrics": {"x": values}}


def env_job(job: Job) -> dict:
    """The thread limits the worker process was started with, and the first import's view."""
    import cv2

    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
    return {
        "outcome": "done",
        "metrics": {"env": {k: os.environ.get(k) for k in names}, "cv2": cv2.getNumThreads()},
    }


def _jobs(n: int) -> list[Job]:
    return [Job(key=f"j/{i:03d}", seed=i, policy="p", settings={"i": i}) for i in range(n)]


def _expected(jobs: list[Job]) -> list[dict]:
    return [summary_key(_sweep.execute(noisy_job, job)) for job in jobs]


def _listening(pids: list[int]) -> list[tuple[str, int]]:
    """(address, port) of every listening inet socket of these processes (from /proc/net)."""
    found = []
    for pid in pids:
        try:
            for c in psutil.Process(pid).net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN:
                    found.append((c.laddr.ip, c.laddr.port))
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def test_local_cluster_listens_on_loopback_only_and_runs_jobs(tmp_path):
    jobs = _jobs(6)
    with _sweep.open_client(EngineSettings(workers=2)) as client:
        me = psutil.Process()
        tree = [me.pid] + [p.pid for p in me.children(recursive=True)]
        sockets = _listening(tree)
        info = client.scheduler_info()
        assert len(info["workers"]) == 2
        # HTTP on the scheduler: a health check, no dashboard, no cluster pages.
        http = f"http://127.0.0.1:{info['services']['dashboard']}"
        assert urllib.request.urlopen(f"{http}/health").status == 200
        for page in ("/status", "/info/main/workers.html", "/json/counts.json"):
            with pytest.raises(urllib.error.HTTPError, match="404"):
                urllib.request.urlopen(http + page)
        records = run_jobs(noisy_job, jobs, tmp_path, client=client, progress=False)
        limits = run_jobs(env_job, [Job("env", 0, "p")], tmp_path / "env", client=client)
        sockets += _listening([me.pid] + [p.pid for p in me.children(recursive=True)])
    # The scheduler and the workers listen (so the check sees something), on loopback only.
    assert len({port for _, port in sockets}) >= 3
    assert {ip for ip, _ in sockets} <= {"127.0.0.1", "::1"}, sockets
    assert [summary_key(r) for r in records] == _expected(jobs)
    # One thread per worker process for OpenMP, BLAS, numba and OpenCV.
    assert set(limits[0]["metrics"]["env"].values()) == {"1"}
    assert limits[0]["metrics"]["cv2"] == 1


def test_results_are_identical_on_one_and_two_workers_and_a_failing_job_is_recorded(tmp_path):
    jobs = _jobs(16)
    one = run_jobs(noisy_job, jobs, tmp_path / "one", engine=EngineSettings(workers=1))
    two = run_jobs(noisy_job, jobs, tmp_path / "two", engine=EngineSettings(workers=2))
    assert [summary_key(r) for r in one] == [summary_key(r) for r in two] == _expected(jobs)
    failed = [r for r in two if r["outcome"] == "error"]
    assert [r["seed"] for r in failed] == [13]
    assert failed[0]["error"] == "ValueError: image motion too fast"
    # Every job is in runs.jsonl once, with its settings, and the file is plain JSON lines.
    lines = (tmp_path / "two" / "runs.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["key"] for x in lines) == [j.key for j in jobs]


def test_a_recorded_job_is_not_run_again_and_other_settings_are_refused(tmp_path):
    jobs = _jobs(4)
    first = run_jobs(noisy_job, jobs, tmp_path, engine=EngineSettings(workers=1))

    def must_not_run(job):
        raise AssertionError("ran again")

    again = run_jobs(must_not_run, jobs, tmp_path, engine=EngineSettings(workers=1))
    assert again == first
    changed = [Job(key=j.key, seed=j.seed, policy="p", settings={"i": -1}) for j in jobs]
    with pytest.raises(ValueError, match="other settings"):
        run_jobs(noisy_job, changed, tmp_path, engine=EngineSettings(workers=1))


def test_a_half_written_last_line_is_dropped_and_that_job_run_again(tmp_path):
    jobs = _jobs(3)
    run_jobs(noisy_job, jobs[:2], tmp_path, engine=EngineSettings(workers=1))
    path = tmp_path / "runs.jsonl"
    with path.open("a") as f:
        f.write('{"key": "j/002", "seed": 2, "pol')  # what a kill during the write leaves
    assert [r["key"] for r in read_runs(path)] == ["j/000", "j/001"]
    records = run_jobs(noisy_job, jobs, tmp_path, engine=EngineSettings(workers=1))
    assert [summary_key(r) for r in records] == _expected(jobs)
    assert len(path.read_text().splitlines()) == 3
    path.write_text('{"key": "a"}\nnot json\n{"key": "b"}\n')
    with pytest.raises(ValueError, match=r"runs\.jsonl:2 is not a JSON record"):
        read_runs(path)


_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from experiments._sweep import EngineSettings, Job, run_jobs

    def slow_job(job):
        time.sleep(0.4)
        return {"outcome": "done", "metrics": {"x": np.random.default_rng(job.seed).normal()}}

    if __name__ == "__main__":
        n = int(sys.argv[2])
        jobs = [Job(key=f"k{i:02d}", seed=i, policy="p", settings={}) for i in range(n)]
        run_jobs(slow_job, jobs, sys.argv[1], engine=EngineSettings(workers=2), progress=False)
    """
)


@pytest.mark.slow
def test_a_killed_sweep_resumes_without_losing_or_repeating_a_run(tmp_path):
    script = tmp_path / "sweep_script.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    n = 24
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), str(n)], env=env, start_new_session=True
    )
    runs = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if runs.exists() and len(runs.read_text().splitlines()) >= 5:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its whole local cluster
    proc.wait()
    part = len(runs.read_text().splitlines())
    assert 5 <= part < n
    subprocess.run([sys.executable, str(script), str(out), str(n)], env=env, check=True)
    whole = tmp_path / "whole"
    subprocess.run([sys.executable, str(script), str(whole), str(n)], env=env, check=True)

    def keyed(folder):
        records = read_runs(folder / "runs.jsonl")
        return sorted((r["key"], json.dumps(summary_key(r), sort_keys=True)) for r in records)

    resumed = keyed(out)
    assert [k for k, _ in resumed] == [f"k{i:02d}" for i in range(n)]  # none lost, none twice
    assert resumed == keyed(whole)


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [str(DASK), *args],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        # The workers import the job functions from this file, as they would from the project.
        env={**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{REPO / 'tests'}"},
        start_new_session=True,
    )


def _wait_for_address(file: Path, procs, log: Path) -> str:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if file.exists() and file.stat().st_size > 0:
            try:
                return json.loads(file.read_text())["address"]
            except json.JSONDecodeError:
                pass
        if any(p.poll() is not None for p in procs):
            break
        time.sleep(0.1)
    raise AssertionError(f"no scheduler came up: {log.read_text()[-2000:]}")


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _cluster_through(tmp_path: Path, extra: list[str]) -> tuple[str, list]:
    file = tmp_path / "scheduler.json"
    common = ["--no-dashboard", *extra]
    sched = _start(
        ["scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", str(file), *common],
        tmp_path / "scheduler.log",
    )
    procs = [sched]
    address = _wait_for_address(file, procs, tmp_path / "scheduler.log")
    for k in range(2):
        procs.append(
            _start(
                ["worker", address, "--nthreads", "1", "--host", "127.0.0.1", *common],
                tmp_path / f"worker{k}.log",
            )
        )
    return address, procs


def _wait_for_workers(client, n: int) -> None:
    client.wait_for_workers(n, timeout=60)


@pytest.mark.slow
def test_a_sweep_runs_through_a_real_scheduler_and_two_workers_on_localhost(tmp_path):
    from distributed import Client

    address, procs = _cluster_through(tmp_path, [])
    try:
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address) as client:
            _wait_for_workers(client, 2)
        jobs = _jobs(8)
        records = run_jobs(
            noisy_job, jobs, tmp_path / "out", engine=EngineSettings(scheduler=address)
        )
    finally:
        _stop(procs)
    assert [summary_key(r) for r in records] == _expected(jobs)


def _certificates(folder: Path) -> dict[str, Path]:
    """A throw-away CA and one certificate it signs for 127.0.0.1 (openssl)."""
    folder.mkdir(parents=True, exist_ok=True)
    ca_key, ca, key, csr, cert = (
        folder / n for n in ("ca.key", "ca.pem", "k.pem", "c.csr", "c.pem")
    )
    ext = folder / "ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")

    def ssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca),
        "-days", "1", "-subj", "/CN=test-ca")  # fmt: skip
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr),
        "-subj", "/CN=localhost")  # fmt: skip
    ssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
        "-CAcreateserial", "-out", str(cert), "-days", "1", "-extfile", str(ext))  # fmt: skip
    return {"ca": ca, "cert": cert, "key": key}


@pytest.mark.slow
def test_a_sweep_runs_through_a_tls_scheduler(tmp_path):
    from distributed import Client
    from distributed.security import Security

    c = _certificates(tmp_path / "cluster")
    stranger = _certificates(tmp_path / "stranger")  # signed by another CA
    tls = ["--tls-ca-file", str(c["ca"]), "--tls-cert", str(c["cert"]), "--tls-key", str(c["key"])]
    address, procs = _cluster_through(tmp_path, ["--protocol", "tls", *tls])
    try:
        assert address.startswith("tls://127.0.0.1:")
        security = Security(
            tls_ca_file=str(c["ca"]), tls_client_cert=str(c["cert"]), tls_client_key=str(c["key"])
        )
        with Client(address, security=security) as client:
            _wait_for_workers(client, 2)
        engine = EngineSettings(
            scheduler=address, tls_ca_file=c["ca"], tls_cert=c["cert"], tls_key=c["key"]
        )
        jobs = _jobs(4)
        records = run_jobs(noisy_job, jobs, tmp_path / "out", engine=engine)
        # Without the certificates the same address does not let the client in, nor with a
        # certificate the cluster's CA did not sign.
        plain = address.replace("tls://", "tcp://")
        with pytest.raises(OSError):
            Client(plain, timeout="3s")
        foreign = Security(
            tls_ca_file=str(c["ca"]),
            tls_client_cert=str(stranger["cert"]),
            tls_client_key=str(stranger["key"]),
        )
        with pytest.raises(OSError):
            Client(address, security=foreign, timeout="3s")
    finally:
        _stop(procs)
    assert [summary_key(r) for r in records] == _expected(jobs)


def test_engine_settings_refuse_bad_combinations(tmp_path):
    with pytest.raises(ValueError, match="--workers"):
        EngineSettings(workers=0)
    with pytest.raises(ValueError, match="tcp://HOST:PORT or tls://"):
        EngineSettings(scheduler="127.0.0.1:8786")
    with pytest.raises(ValueError, match="need --scheduler tls"):
        EngineSettings(tls_ca_file=tmp_path / "ca.pem")
    with pytest.raises(ValueError, match="needs --tls-cert, --tls-key"):
        EngineSettings(scheduler="tls://127.0.0.1:1", tls_ca_file=tmp_path / "ca.pem")
    with pytest.raises(ValueError, match="no such file"):
        EngineSettings(
            scheduler="tls://127.0.0.1:1",
            tls_ca_file=tmp_path / "ca.pem",
            tls_cert=tmp_path / "c.pem",
            tls_key=tmp_path / "k.pem",
        )
    with pytest.raises(ValueError, match="plain"):
        EngineSettings(scheduler="tcp://127.0.0.1:1", tls_key=tmp_path / "k.pem")
    with pytest.raises(ValueError, match="unique"):
        run_jobs(noisy_job, [Job("a", 0, "p"), Job("a", 1, "p")], tmp_path)
    with pytest.raises(ValueError, match="plain JSON"):
        Job("a", 0, "p", settings={"x": object()})


def test_records_name_the_code_that_made_them(tmp_path):
    import shutil

    record = _sweep.execute(noisy_job, Job("a", 0, "p"))
    for package in ("robots", "control", "divergence", "experiments"):
        shutil.copytree(
            REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    assert record["code_version"] == _sweep.source_hash(tmp_path) == _sweep.code_version()
    (tmp_path / "robots" / "notes.txt").write_text("not code")
    assert _sweep.source_hash(tmp_path) == record["code_version"]
    layouts = tmp_path / "robots" / "layouts.py"
    layouts.write_text(layouts.read_text().replace("0.40", "0.41", 1))
    assert _sweep.source_hash(tmp_path) != record["code_version"]


def crash_job(job: Job) -> dict:
    """Kills its worker process for seed 1 (a crash in native code looks like this)."""
    if job.seed == 1:
        os._exit(3)
    return noisy_job(job)


def test_a_job_lost_with_its_worker_is_recorded_and_run_again_on_resume(tmp_path):
    import dask

    jobs = _jobs(3)
    dask.config.set({"distributed.scheduler.allowed-failures": 0})  # no retry on a new worker
    try:
        first = run_jobs(crash_job, jobs, tmp_path, engine=EngineSettings(workers=1))
    finally:
        dask.config.refresh()
    # The crashing job is lost, and so may be a job queued on the same worker when it died.
    assert first[1]["lost"] and first[1]["outcome"] == "error"
    lost = [r for r in first if r["lost"]]
    assert all("KilledWorker" in r["error"] for r in lost)
    kept = [r for r in first if not r["lost"]]
    assert kept and all(summary_key(r) in _expected(jobs) for r in kept)
    # The rerun runs only the lost jobs (here they no longer crash), and nothing else again.
    again = run_jobs(noisy_job, jobs, tmp_path, engine=EngineSettings(workers=1))
    assert [summary_key(r) for r in again] == _expected(jobs)
    assert all(r in again for r in kept)
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 3 + len(lost)


def pid_job(job: Job) -> dict:
    return {"outcome": "done", "metrics": {"pid": os.getpid()}}


def test_a_group_runs_in_one_task_on_one_worker_and_keeps_the_records(tmp_path):
    jobs = _jobs(12)
    with _sweep.open_client(EngineSettings(workers=2)) as client:
        grouped = run_jobs(
            noisy_job, jobs, tmp_path / "a", client=client, group=lambda j: str(j.seed // 4)
        )
        pids = run_jobs(
            pid_job, jobs, tmp_path / "b", client=client, group=lambda j: str(j.seed // 4)
        )
    assert [summary_key(r) for r in grouped] == _expected(jobs)
    by_group = {}
    for r in pids:
        by_group.setdefault(r["seed"] // 4, set()).add(r["metrics"]["pid"])
    assert all(len(p) == 1 for p in by_group.values())


def test_a_second_sweep_on_the_same_folder_is_refused_while_the_first_writes(tmp_path):
    import fcntl

    with (tmp_path / ".runs.lock").open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running sweep holds it
        with pytest.raises(ValueError, match="another sweep is writing to"):
            run_jobs(noisy_job, _jobs(2), tmp_path, engine=EngineSettings(workers=1))
        fcntl.flock(held, fcntl.LOCK_UN)
    assert not (tmp_path / "runs.jsonl").exists()
    records = run_jobs(noisy_job, _jobs(2), tmp_path, engine=EngineSettings(workers=1))
    assert [summary_key(r) for r in records] == _expected(_jobs(2))


def test_summary_only_reads_the_recorded_runs_of_these_jobs_only(tmp_path):
    jobs = [Job(f"k/{i}", seed=i, policy="p", settings={"v": i}) for i in range(4)]
    rows = [
        {"key": "k/0", "seed": 0, "policy": "p", "settings": {"v": 0}, "outcome": "first"},
        {"key": "k/1", "seed": 1, "policy": "p", "settings": {"v": 1}, "lost": True},
        {"key": "k/2", "seed": 2, "policy": "p", "settings": {"v": 99}},  # another sweep's
        {"key": "zz", "seed": 0, "policy": "p", "settings": {}},  # not a job of this sweep
        {"key": "k/3", "seed": 3, "policy": "p", "settings": {"v": 3}},
        {"key": "k/0", "seed": 0, "policy": "p", "settings": {"v": 0}, "outcome": "again"},
    ]
    path = tmp_path / "runs.jsonl"
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"key": "k/1", "se'  # half a line
    path.write_text(text)
    got = _sweep.recorded_runs(tmp_path, jobs)
    assert got == [rows[0], rows[4]]
    assert path.read_text() == text  # only read: the half line is not cut


def test_restart_and_summary_only_exclude_each_other(tmp_path, capsys):
    import argparse

    from experiments import gap_sweep, robustness

    ap = argparse.ArgumentParser()
    _sweep.add_resume_flags(ap, summary="the summary")
    _sweep.check_resume_flags(ap.parse_args(["--restart"]))
    _sweep.check_resume_flags(ap.parse_args(["--summary-only"]))
    with pytest.raises(ValueError, match="exclude each other"):
        _sweep.check_resume_flags(ap.parse_args(["--restart", "--summary-only"]))
    assert "the summary of the runs in OUT/runs.jsonl" in ap.format_help().replace("\n  ", " ")
    for command in (gap_sweep, robustness):
        out = tmp_path / command.__name__
        assert command.main(["--restart", "--summary-only", "--out", str(out)]) == 2
        assert "exclude each other" in capsys.readouterr().err
        assert not out.exists()
