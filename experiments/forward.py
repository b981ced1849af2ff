"""Fig. 3: the camera moves straight towards the piece of bark; the bark should stand out.

Expected (paper Sec. III): the obstacle shows a greater divergence than the distant background, so
it is labelled danger: obstacle danger recall >= 0.8, background danger rate <= 0.05.

Run: `python -m experiments.forward [--out DIR] [--seed N] [--texture NAME] [--obstacle-distance M]
[--frames N] [--speed S] [--noise SIGMA] [--size WxH]`. Writes scene.png (the camera's view, as
the paper's Fig. 2), hazard.png (white danger, grey caution, black safe), ground_truth_hazard.png,
baseline_hazard.png (DIS), figure.png (all of them with the max |D_phi| maps), divergence.png (D_phi
per direction: detector, ground truth, DIS) and metrics.json.
"""

import sys

from experiments._harness import Experiment, main

EXPERIMENT = Experiment(
    name="forward",
    figure="Fig. 3",
    title="forward towards the obstacle",
    motion="forward",
    speed_default=0.003,  # [m/frame]
    pattern="obstacle",
)

if __name__ == "__main__":
    sys.exit(main(EXPERIMENT, __doc__))
