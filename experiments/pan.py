"""Fig. 5: the camera pans (rotates about its vertical axis); the hazard map should be nearly empty.

Expected (paper Sec. II-III): directional divergence is invariant under rotation: danger fraction <=
0.01, caution fraction <= 0.03 of the image.

Run: `python -m experiments.pan [--out DIR] [--seed N] [--texture NAME] [--obstacle-distance M]
[--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png (the camera's view, as
the paper's Fig. 2), hazard.png (white danger, grey caution, black safe), ground_truth_hazard.png,
baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi| maps), divergence.png (D_phi
per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="pan",
    figure="Fig. 5",
    title="rotation (pan)",
    motion="pan",
    speed_default=0.1,  # [deg/frame]
    pattern="empty",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
