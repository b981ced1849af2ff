"""Run every experiment and regenerate results/: ``python -m experiments all``.

The steps are the table :data:`STEPS`, in the order of results/README.md: the theory figure
(experiments.theory), the single-motion experiments of Figs. 3-6 (forward, parallel, pan, tilt,
roll, pan while moving forward), Figs. 3-6 again on the `wall` texture and on the portrait
photograph (results/textures/), the gap run of Figs. 7-9, the error model's calibration study
(divergence.calibration, default grid), the streaming command on a rendered clip
(experiments.stream_demo), the detector-vs-DIS speed benchmark and the Monte Carlo gap sweep; then
results/README.md, a table of every experiment's metrics against its expected pattern, with the
figures.

Independent steps run side by side in ``--jobs`` worker processes (default: one per core), each
keeping one warm rig (robots.worker.Worker) for the steps it is given; every step writes only its
own folder, and a step's outputs do not depend on the process it ran in or on what ran there
before (tests/test_worker.py), so the results are the same for any ``--jobs``. Steps marked
``alone`` run afterwards with nothing beside them: the benchmark, because it times, and the sweep,
which spreads its runs over the cores itself. Each step prints one summary line; ``--verbose``
shows everything the steps and the simulator print.

To add a step: write a function ``(results_root, worker) -> summary line`` and add a
:class:`Step` row to :data:`STEPS` (``rig=True`` if it renders, ``alone=True`` if it must not share
the machine). results/run_times.json records every step's seconds.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import importlib
import io
import multiprocessing
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from experiments._report import OTHER_TEXTURES, TEXTURE_EXPERIMENTS

SINGLE = ("forward", "parallel", "pan", "tilt", "roll", "pan_forward")
VIDEO_STEPS = ("forward", "gap_run")  # steps that also write the three-panel video and its GIF
SWEEP_FLAGS = ("--policies", "detector,dis,straight", "--restart")  # the gap sweep, from scratch
# Layouts of the gap sweep in `make reproduce`: 8 keep the whole run within its 5 minutes on a
# 2-core machine (20 took 137-152 s of it alone); the larger sweeps run behind their own flags
# (docs/sweeps.md).
SWEEP_RUNS = 8


@dataclass(frozen=True)
class Step:
    """One row of the pipeline."""

    name: str  # results/<name>/ and the key in run_times.json
    run: Callable[..., str]  # (results_root: Path, worker: Worker | None) -> one summary line
    rig: bool = False  # renders: give it the process's warm robots.worker.Worker
    alone: bool = False  # must not share the machine (timing, or parallel itself): run last


def _checked(name: str, code: int | None) -> None:
    if code:
        raise RuntimeError(f"step {name} failed with exit code {code}")


def _theory(results: Path, worker) -> str:
    from experiments import theory

    _checked("theory", theory.main(["--out", str(results / "theory")]))
    return f"theory: analytic D_phi maps and bounds; wrote {results / 'theory'}"


def _single(name: str, texture: str | None = None) -> Callable[..., str]:
    """A Figs. 3-6 experiment; with ``texture``, on that obstacle texture (results/textures/)."""

    def run(results: Path, worker) -> str:
        from experiments import _harness, _report

        module = importlib.import_module(f"experiments.{name}")
        out = results / name if texture is None else _report.texture_results(results, texture, name)
        flags = ["--out", str(out)] + ([] if texture is None else ["--texture", texture])
        if name in VIDEO_STEPS and texture is None:
            flags += ["--video", str(out / "run.mp4")]  # and run.gif, shown atop results/README
        _checked(name, _harness.main(module.EXPERIMENT, module.__doc__, flags, worker=worker))
        line = _harness.summary_line(module.EXPERIMENT, out)
        return line if texture is None else f"{line} [{texture}]"

    return run


def _calibration(results: Path, worker) -> str:
    from divergence import calibration

    out = results / "calibration"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        _checked("calibration", calibration.main(["--out", str(out)]))
    return f"calibration: the default grid of the error model's calibration study; wrote {out}"


def _gap_run(results: Path, worker) -> str:
    from experiments import gap_run

    out = results / "gap_run"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        _checked(
            "gap_run",
            gap_run.main(["--out", str(out), "--video", str(out / "run.mp4")], worker=worker),
        )
    return stdout.getvalue().strip().splitlines()[-1]


def _benchmark(results: Path, worker) -> str:
    import json

    from divergence import benchmark

    out = results / "benchmark" / "benchmark.json"
    # 9 timed rounds, as docs/detector.md's measurements (the module's default is 15): the
    # pipeline keeps its 5-minute budget with the detector's D pass (step 16).
    code = benchmark.main(["--out", str(out), "--repeats", "9"])
    _checked("benchmark", code if isinstance(code, int) else 0)  # it returns its result dict
    b = json.loads(out.read_text())
    return (
        f"benchmark: detector {b['detector_ms_per_frame']:.2f} ms/frame, DIS baseline "
        f"{b['baseline_ms_per_frame']:.2f} ms/frame, ratio {b['ratio_detector_to_baseline']:.2f}"
    )


def _stream(results: Path, worker) -> str:
    from experiments import stream_demo

    out = results / "stream"
    _checked("stream", stream_demo.main(["--out", str(out)], worker=worker))
    return f"stream: the streaming command on a rendered clip; wrote {out}"


def _gap_sweep(runs: int) -> Callable[..., str]:
    def run(results: Path, worker) -> str:
        from experiments import gap_sweep

        stdout = io.StringIO()
        with contextlib.redirect_stdout(stdout):
            _checked(
                "gap_sweep",
                gap_sweep.main(
                    ["--runs", str(runs), "--out", str(results / "gap_sweep"), *SWEEP_FLAGS]
                ),
            )
        return "gap_sweep: " + stdout.getvalue().strip().splitlines()[-1]

    return run


def steps(*, sweep_runs: int = SWEEP_RUNS) -> tuple[Step, ...]:
    """The pipeline, in the order results/README.md reports it."""
    return (
        Step("theory", _theory),
        *(Step(name, _single(name), rig=True) for name in SINGLE),
        *(
            Step(f"{name}_{texture}", _single(name, texture), rig=True)
            for texture in OTHER_TEXTURES
            for name in TEXTURE_EXPERIMENTS
        ),
        Step("gap_run", _gap_run, rig=True),
        Step("calibration", _calibration),
        Step("stream", _stream, rig=True),
        Step("benchmark", _benchmark, alone=True),
        Step("gap_sweep", _gap_sweep(sweep_runs), alone=True),
    )


STEPS = steps()

# ------------------------------------------------------------------------------ running steps

_WORKER = None  # this process's warm rig, made at its first rendering step


def _process_worker():
    global _WORKER
    if _WORKER is None:
        import atexit

        from robots.worker import Worker

        _WORKER = Worker()
        atexit.register(_WORKER.close)  # quietly, before the interpreter tears PyBullet down
    return _WORKER


def _run_step(name: str, sweep_runs: int, results: Path, verbose: bool) -> tuple[str, str, float]:
    """Run the step called ``name`` in this process; returns (name, summary line, seconds)."""
    (step,) = [s for s in steps(sweep_runs=sweep_runs) if s.name == name]
    started = time.perf_counter()
    worker = _process_worker() if step.rig else None
    if verbose:
        line = step.run(results, worker)
    else:
        with contextlib.redirect_stdout(io.StringIO()):
            line = step.run(results, worker)
    return step.name, line, time.perf_counter() - started


def _init_child(verbose: bool) -> None:
    from robots._output import set_verbose

    set_verbose(verbose)


def run_steps(results: Path, *, sweep_runs: int, jobs: int, verbose: bool) -> dict[str, float]:
    """Run every step: the shared ones on ``jobs`` processes, then the ``alone`` ones here."""
    from tqdm import tqdm

    selected = steps(sweep_runs=sweep_runs)
    timings: dict[str, float] = {}
    shared = [s for s in selected if not s.alone]
    alone = [s for s in selected if s.alone]
    bar = tqdm(total=len(selected), desc="experiments", unit="step", disable=None)

    def done(name: str, line: str, seconds: float) -> None:
        timings[name] = seconds
        bar.write(f"{line} ({seconds:.0f} s)")
        bar.update(1)

    if jobs > 1 and len(shared) > 1:
        # Worker processes find these functions by their module's import name (run as
        # `python -m experiments`, this module is __main__, which a spawned process cannot see).
        here = importlib.import_module("experiments.__main__")
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=jobs, mp_context=context, initializer=here._init_child, initargs=(verbose,)
        ) as pool:
            # The longest first, so that the processes finish together.
            order = sorted(shared, key=lambda s: s.name != "gap_run")
            futures = [
                pool.submit(here._run_step, s.name, sweep_runs, results, verbose) for s in order
            ]
            for future in concurrent.futures.as_completed(futures):
                done(*future.result())
    else:
        for step in shared:
            done(*_run_step(step.name, sweep_runs, results, verbose))
    if _WORKER is not None:
        _WORKER.close()
    for step in alone:
        done(*_run_step(step.name, sweep_runs, results, verbose))
    bar.close()
    return {s.name: timings[s.name] for s in selected}


def main(argv: list[str] | None = None) -> int:
    import os

    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    parser.add_argument("what", choices=["all"], help="which experiments to run")
    parser.add_argument("--results", type=Path, default=Path("results"), help="output root folder")
    parser.add_argument(
        "--sweep-runs",
        type=int,
        default=SWEEP_RUNS,
        help="layouts of the gap sweep (default: %(default)s)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="processes for the steps that run side by side (default: the cores, %(default)s)",
    )
    parser.add_argument(
        "--verbose", action="store_true", help="show what the steps and the simulator print"
    )
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.sweep_runs < 1:
        parser.error(f"--sweep-runs must be at least 1, got {args.sweep_runs}")

    from robots._output import set_verbose

    set_verbose(args.verbose)
    from experiments import _report

    started = time.perf_counter()
    timings = run_steps(
        args.results, sweep_runs=args.sweep_runs, jobs=args.jobs, verbose=args.verbose
    )
    _report.write_results_readme(args.results, SINGLE, timings)
    print(f"wrote {args.results / 'README.md'} ({time.perf_counter() - started:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
