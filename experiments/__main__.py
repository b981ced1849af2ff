"""Run every experiment and regenerate results/: ``python -m experiments all``.

Until the experiment scripts land, the main job captures one sequence of each trajectory kind
into ``results/captures/<motion>/``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

MOTIONS = ("forward", "parallel", "pan", "tilt", "roll")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    parser.add_argument("what", choices=["all"], help="which experiments to run")
    parser.add_argument("--results", type=Path, default=Path("results"), help="output root folder")
    args = parser.parse_args(argv)

    from robots import capture

    for motion in MOTIONS:
        code = capture.main(["--motion", motion, "--out", str(args.results / "captures" / motion)])
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
