"""Tilt (Sec. III, with pan and roll): the camera rotates about its horizontal axis; empty map.

Expected: as for pan, danger fraction <= 0.01, caution fraction <= 0.03 of the image.

Run: `python -m experiments.tilt [--out DIR] [--seed N] [--texture NAME] [--obstacle-distance M]
[--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png (the camera's view, as
the paper's Fig. 2), hazard.png (white danger, grey caution, black safe), ground_truth_hazard.png,
baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi| maps), divergence.png (D_phi
per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="tilt",
    figure="Sec. III (tilt)",
    title="rotation (tilt)",
    motion="tilt",
    speed_default=0.1,  # [deg/frame]
    pattern="empty",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
