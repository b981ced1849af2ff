"""Pan while moving forward: rotation does not hide an approaching obstacle (paper Sec. II).

Expected: as for the forward run, obstacle danger recall >= 0.8 and background danger rate <= 0.05,
while the camera also pans at --speed deg/frame (forward part: 3 mm/frame).

Run: `python -m experiments.pan_forward [--out DIR] [--seed N] [--texture NAME]
[--obstacle-distance M] [--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png
(the camera's view, as the paper's Fig. 2), hazard.png (white danger, grey caution, black safe),
ground_truth_hazard.png, baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi|
maps), divergence.png (D_phi per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="pan_forward",
    figure="Sec. II claim",
    title="pan while moving forward",
    motion="pan_forward",
    speed_default=0.05,  # [deg/frame]
    pattern="obstacle",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
