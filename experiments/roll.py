"""Fig. 6: the camera rolls about its optical axis; a few small spurious regions at most.

Expected (paper Sec. III): the whirlpool flow has no divergence: danger fraction <= 0.01, caution
fraction <= 0.03 of the image.

Run: `python -m experiments.roll [--out DIR] [--seed N] [--texture NAME] [--obstacle-distance M]
[--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png (the camera's view, as
the paper's Fig. 2), hazard.png (white danger, grey caution, black safe), ground_truth_hazard.png,
baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi| maps), divergence.png (D_phi
per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="roll",
    figure="Fig. 6",
    title="rotation (roll)",
    motion="roll",
    speed_default=0.3,  # [deg/frame]
    pattern="empty",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
