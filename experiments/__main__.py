"""Run every experiment and regenerate results/: ``python -m experiments all``.

In order: the theory figure (experiments.theory), the single-motion experiments of Figs. 3-6
(forward, parallel, pan, tilt, roll, pan while moving forward), the gap run of Figs. 7-9, the
detector-vs-DIS speed benchmark and the Monte Carlo gap sweep; then results/README.md, a table
of every experiment's metrics against its expected pattern, with the figures.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

SINGLE = ("forward", "parallel", "pan", "tilt", "roll", "pan_forward")
SWEEP_FLAGS = ("--policies", "detector,dis,straight", "--restart")  # the gap sweep, from scratch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    parser.add_argument("what", choices=["all"], help="which experiments to run")
    parser.add_argument("--results", type=Path, default=Path("results"), help="output root folder")
    parser.add_argument(
        "--sweep-runs", type=int, default=20, help="layouts of the gap sweep (default: %(default)s)"
    )
    args = parser.parse_args(argv)

    from divergence import benchmark
    from experiments import _harness, _report, gap_run, gap_sweep, stream_demo, theory

    timings = {}

    def timed(name, fn):
        started = time.perf_counter()
        print(f"== {name}", flush=True)
        code = fn()
        timings[name] = time.perf_counter() - started
        if code:
            raise SystemExit(code)

    timed("theory", lambda: theory.main(["--out", str(args.results / "theory")]))
    for name in SINGLE:
        module = importlib.import_module(f"experiments.{name}")
        timed(
            name,
            lambda m=module, n=name: _harness.main(
                m.EXPERIMENT, m.__doc__, ["--out", str(args.results / n)]
            ),
        )
    timed("gap_run", lambda: gap_run.main(["--out", str(args.results / "gap_run")]))
    bench_out = args.results / "benchmark" / "benchmark.json"
    timed("benchmark", lambda: benchmark.main(["--out", str(bench_out)]) and 0)
    timed("stream", lambda: stream_demo.main(["--out", str(args.results / "stream")]))
    timed(
        "gap_sweep",
        lambda: gap_sweep.main(
            ["--runs", str(args.sweep_runs), "--out", str(args.results / "gap_sweep"), *SWEEP_FLAGS]
        ),
    )
    _report.write_results_readme(args.results, SINGLE, timings)
    print(f"wrote {args.results / 'README.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
