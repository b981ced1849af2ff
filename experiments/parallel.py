"""Fig. 4: the camera moves parallel to the bark; the flow discontinuities at its edges stand out.

Expected (paper Sec. III): the fronto-parallel faces give no divergence, the motion boundaries do:
boundary flag rate >= 3 x interior flag rate, interior danger rate <= 0.05.

Run: `python -m experiments.parallel [--out DIR] [--seed N] [--texture NAME] [--obstacle-distance M]
[--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png (the camera's view, as
the paper's Fig. 2), hazard.png (white danger, grey caution, black safe), ground_truth_hazard.png,
baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi| maps), divergence.png (D_phi
per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="parallel",
    figure="Fig. 4",
    title="parallel translation",
    motion="parallel",
    speed_default=0.001,  # [m/frame]
    pattern="boundaries",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
