r"""The detector on a stream of frames, time to contact, and a command for videos and frame folders.

:class:`StreamingDetector` takes grey frames one at a time (:meth:`~StreamingDetector.push`) and,
once it holds a full window of N frames, gives a :class:`StreamWindow` every ``stride`` frames: a
sliding window over the stream, with the batch detector's (:func:`divergence.detector.detect`)
output for the window, the per-pixel time to contact and, per section of the 3 x 3 grid, the time
to contact of its most dangerous part and the navigation rule's choice
(:func:`divergence.hazard.grid_hazard_indices`, :func:`divergence.hazard.choose_section`).

How the window's sums are kept
------------------------------
The detector's fit needs, per pixel block and direction, sums over the window's central frames
(k = 2 .. N-3) of seven products of the sample (:data:`divergence._accumulation.BLOCK_SUMS`), and
with the changing flow's terms the same products weighted by the sample's time from the window's
middle, tau and tau^2 (:data:`divergence._accumulation.TIME_SUMS`; moved to the new middle in
float64 when the window moves on, :func:`divergence._accumulation.recentre_times`).
With the halves' test (step 14 of divergence.detector) the two halves of the central frames
are summed apart, each with its times from its own middle, and the fit takes both
(:func:`divergence.detector.fine_estimate`: the whole window's fit of the two together, each
half's, the blend). They are kept as running sums, one per half: when the window moves on, the
central frames that enter a half are accumulated with the detector's own per-frame step
(:func:`divergence.detector._accumulate_filtered`, the kernel
:func:`divergence._accumulation.accumulate_blocks`) and added, those that leave are accumulated
again and subtracted, both in place (the kernel adds each image row's sums to the running sums,
negated for a frame that leaves; float64, each frame's products float32, as in the batch).
The frames are smoothed and differentiated once, on arrival, by the batch's filter. The fit,
the information test and the labels are the batch's functions on these sums.

The coarse flow (the integer shift by which frame k+m is sampled, and the smooth flow whose
across-direction part enters every sample) must be the same for every frame of a window's sums.
It is held: estimated by the batch's coarse pass on a full window (the smooth flow then by its
first fine pass, :func:`divergence.detector._fine_flow`), then kept for ``flow_every``
frames (default 4: held longer, a change of motion leaves the shift behind; see FLOW_EVERY).
When it is re-estimated the window's sums are rebuilt from its frames (filtered on arrival) by
the batch's accumulation step, so at that window the output is the batch detector's, bit for bit.
In between, the output is the batch detector's on the same N frames with the held coarse flow,
to float rounding (D and stderr within 1e-7 / frame, informative masks and labels identical:
tests/test_stream.py). The batch detector would estimate the coarse flow from each window
afresh; re-estimating it every window and rebuilding only what changed does not pay: its
rounding to an integer shift changes at 2-5 % of the pixels from one window to the next, in
every image row, so nearly all sums would be rebuilt (measured on the synthetic approach).
``flow_every=1`` gives the batch detector's output for every window, at the batch's cost.

Windows whose image motion exceeds ``max_image_motion_px`` (where :func:`detect` raises) carry
no information (every label NO_INFORMATION, ``StreamWindow.too_fast``).

Time to contact
---------------
D_phi (1 / frame) is an inverse time to contact. At ``fps`` frames per second the per-pixel time
to contact is ``1 / (fps max_phi D_phi)`` s over the informative directions with D > 0
(:func:`divergence.hazard.time_to_contact_s`); the hazard levels are times
(:class:`divergence.hazard.TimeToContactLevels`), or distances at a known speed as in the
experiments. Under rotation the camera's own turning adds to the image flow but not, to first
order, to D (docs/design.md §3; pan and tilt leave about ``2 |omega| r / f``): the time to
contact is that of the translation, whatever the rotation.

The command
-----------
``python -m divergence.stream INPUT --out DIR`` runs the detector over a video file (anything
OpenCV reads), a folder of images (sorted by name) or a glob, and writes ``DIR/overlay.mp4``
(each frame with its hazard map blended in the paper's colours, the 3 x 3 grid, the steering
arrow, the central section's time to contact), ``DIR/windows.jsonl`` (one JSON object per
window) and ``DIR/summary.png`` (time to contact and danger fraction over time, per section).
Bad input: one error line, exit status 2, nothing half-written (temporary names, then renamed).
"""

from __future__ import annotations

import argparse
import glob as globlib
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from divergence import _accumulation, _filters, _masks, _resample, noise
from divergence import detector as _det
from divergence.detection import Detection
from divergence.detector import DetectorParams
from divergence.hazard import (
    HazardLevels,
    TimeToContactLevels,
    choose_section,
    grid_hazard_indices,
    label_hazard,
    region_time_to_contact_s,
    time_to_contact_s,
)

__all__ = ["StreamWindow", "StreamingDetector", "main"]

GRID = (3, 3)  # sections of the navigation rule (the paper: 3 x 3)
CAUTION_WEIGHT = 0.1  # hazard index = danger + 0.1 caution (the paper)
# [frames] the coarse flow is re-estimated every this many frames. Held longer, a change of
# motion leaves the held shift behind: on a rendered approach followed by a pan
# (experiments/stream_demo.py's clip), holding it 24 frames left 16 % false danger in every
# pan-only window, 8 and 4 none, like re-estimating every window (docs/stream.md; with the
# model before its calibration 8 gave 2 % in one window, 4 none).
FLOW_EVERY = 4
_DEFAULT_PARAMS = DetectorParams()
_DEFAULT_TTC = TimeToContactLevels()


@dataclass(frozen=True)
class StreamWindow:
    """One window of the stream.

    first_frame, last_frame: stream indices of the window's first and last frame (inclusive).
    detection: the batch detector's output for the window (:class:`divergence.detection.Detection`).
    ttc_s: ``(H, W)`` time to contact in seconds (NaN where no informative direction has D > 0).
    region_ttc_s: ``(3, 3)`` per grid section, the median time to contact of its most dangerous
    part (its pixels of the highest label), NaN where none.
    hazard_indices: ``(3, 3)`` danger + 0.1 caution pixels per section; steer: the chosen
    (row, col). flow_first_frame: first frame of the window the coarse flow was estimated on.
    too_fast: the window's image motion exceeded the detector's limit (no information).
    """

    first_frame: int
    last_frame: int
    detection: Detection
    ttc_s: np.ndarray
    region_ttc_s: np.ndarray
    hazard_indices: np.ndarray
    steer: tuple[int, int]
    flow_first_frame: int
    too_fast: bool


class StreamingDetector:
    """Sliding-window directional-divergence detector over a stream of grey frames.

    Parameters
    ----------
    intrinsics : 3 x 3 K or an object with ``.K`` (checked against the first frame's size).
    fps : frame rate [frames / s], for the time to contact (and the levels when they are times).
    window : frames N per window (>= 5).
    stride : a window is given every ``stride`` frames (>= 1).
    params : the detector's :class:`divergence.detector.DetectorParams` (``pyramid_level`` 0).
    levels : :class:`divergence.hazard.TimeToContactLevels` (times), or
        :class:`divergence.hazard.HazardLevels` (distances) with ``speed_m_per_frame``.
    speed_m_per_frame : known forward speed [m / frame], only with distance levels.
    flow_every : the coarse flow is re-estimated every this many frames (default
        :data:`FLOW_EVERY`, 4).
    """

    def __init__(
        self,
        intrinsics: object,
        *,
        fps: float,
        window: int = 24,
        stride: int = 1,
        params: DetectorParams = _DEFAULT_PARAMS,
        levels: TimeToContactLevels | HazardLevels = _DEFAULT_TTC,
        speed_m_per_frame: float | None = None,
        flow_every: int | None = None,
    ) -> None:
        if not isinstance(params, DetectorParams):
            raise ValueError(f"params must be a DetectorParams, got {type(params).__name__}")
        if params.pyramid_level != 0:
            raise ValueError(
                f"the stream runs at full resolution: pyramid_level must be 0, got "
                f"{params.pyramid_level!r}"
            )
        if params.photometric_normalisation:
            raise ValueError(
                "the stream does not normalise gains (photometric_normalisation must be False): "
                "the gains are referred to each window's middle frame"
            )
        for name, value, low in (("window", window, 5), ("stride", stride, 1)):
            if not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        flow_every = FLOW_EVERY if flow_every is None else flow_every
        if not isinstance(flow_every, int | np.integer) or flow_every < 1:
            raise ValueError(f"flow_every must be an integer >= 1, got {flow_every!r}")
        rate = float(fps) if isinstance(fps, int | float | np.number) else float("nan")
        if not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"fps must be a positive finite frame rate, got {fps!r}")
        if isinstance(levels, TimeToContactLevels):
            if speed_m_per_frame is not None:
                raise ValueError("speed_m_per_frame goes with distance levels (HazardLevels) only")
            self._levels, self._speed = levels.as_distance_levels(rate)
        elif isinstance(levels, HazardLevels):
            if speed_m_per_frame is None:
                raise ValueError("distance levels (HazardLevels) need speed_m_per_frame")
            self._levels, self._speed = levels, float(speed_m_per_frame)
            levels.thresholds_per_frame(self._speed)  # checks the speed
        else:
            raise ValueError(
                f"levels must be TimeToContactLevels or HazardLevels, got {type(levels).__name__}"
            )
        self.intrinsics = intrinsics
        self.fps = rate
        self.window = int(window)
        self.stride = int(stride)
        self.params = params
        self.flow_every = int(flow_every)
        self._n_pushed = 0
        self._shape: tuple[int, int] | None = None

    # ------------------------------------------------------------------------- set-up

    def _start(self, height: int, width: int) -> None:
        params, n = self.params, self.window
        _det.check_intrinsics(self.intrinsics, height, width)
        margin = _det._border_margin(params)
        smallest = 2 * (params.window_px + 2 * margin)
        if min(height, width) < smallest:
            raise ValueError(
                f"frames must be at least {smallest} px on each side for a {params.window_px} px "
                f"window and a coarse pass, got {width} x {height}"
            )
        self._shape = (height, width)
        self._margin = margin
        self._half = _det.temporal_stencil(n) // 2
        self._d_caution = self._levels.thresholds_per_frame(self._speed)[1]
        # Raw and half-resolution frames in double rings: frame i at i % N and i % N + N, so a
        # window is a contiguous (N, H, W) view. Filtered frames (smoothed, gradient) in a ring
        # long enough for the frames that leave between two windows.
        self._raw = np.empty((2 * n, height, width), np.float32)
        probe = cv2.pyrDown(self._raw[0])
        self._half_res = np.empty((2 * n, *probe.shape), np.float32)
        self._ring = n + self.stride + 1
        self._smoothed = np.empty((self._ring, height, width), np.float32)
        self._gx = np.empty((self._ring, height, width), np.float32)
        self._gy = np.empty((self._ring, height, width), np.float32)
        # Per frame, 1 near a pixel the sensor clipped (detector.clipped_mask), in the same ring.
        self._clip = np.zeros((self._ring, height, width), np.uint8)
        # Block sums per run of the fine pass (detector.fine_runs: the window's halves, or all
        # its central frames), and the (first, last) central frames each one sums.
        self._runs = _det.fine_runs(n, self.params)
        self._sums: list[np.ndarray] = []
        self._sums_central: list[tuple[int, int]] = []
        self._flow_first: int | None = None  # first frame of the window the flow came from
        self._last_output: int | None = None

    def _check_frame(self, frame: object) -> np.ndarray:
        arr = np.asarray(frame)
        if arr.ndim != 2:
            raise ValueError(f"frame must be a grey (H, W) array, got shape {arr.shape}")
        if arr.dtype != np.uint8 and not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"frame must be uint8 or floating point, got dtype {arr.dtype}")
        if self._shape is not None and arr.shape != self._shape:
            raise ValueError(
                f"frame {self._n_pushed} has size {arr.shape[1]} x {arr.shape[0]}, the stream's "
                f"frames are {self._shape[1]} x {self._shape[0]}"
            )
        with np.errstate(over="ignore"):
            out = np.ascontiguousarray(arr, dtype=np.float32)
        if arr.dtype != np.uint8 and not _masks.all_finite(out):
            raise ValueError(f"frame {self._n_pushed} has NaN or infinite pixels")
        return out

    # ------------------------------------------------------------------------- stream

    def push(self, frame: np.ndarray) -> StreamWindow | None:
        """Add the next grey frame ``(H, W)`` (uint8 or float, 0..255); return a window when one
        is due (the first full window, then every ``stride`` frames), else None."""
        grey = self._check_frame(frame)
        if self._shape is None:
            self._start(*grey.shape)
        clip = None
        if self.params.drop_clipped:
            clip = _det.clipped_mask(np.asarray(frame)[None], self.params.smoothing_sigma_px)
        i = self._n_pushed
        n = self.window
        self._raw[i % n] = grey
        self._raw[i % n + n] = grey
        cv2.pyrDown(grey, dst=self._half_res[i % n])
        self._half_res[i % n + n] = self._half_res[i % n]
        r = i % self._ring
        self._clip[r] = 0 if clip is None else clip[:, 0]
        smoothed, gx, gy = (a[r : r + 1] for a in (self._smoothed, self._gx, self._gy))
        # The batch's filter, frame by frame (each frame is filtered alone there too).
        _filters.smooth_and_gradients(
            grey[None], self.params.smoothing_sigma_px, np.zeros(1, np.int64), smoothed, gx, gy
        )
        self._n_pushed = i + 1
        first = i - n + 1
        if first < 0:
            return None
        if self._last_output is not None and first - self._last_output < self.stride:
            return None
        self._last_output = first
        return self._window(first)

    def _frames(self, first: int) -> tuple[np.ndarray, np.ndarray]:
        s = first % self.window
        return self._raw[s : s + self.window], self._half_res[s : s + self.window]

    def _window(self, first: int) -> StreamWindow:
        params, n = self.params, self.window
        stack, half_res = self._frames(first)
        coarse = half_res if params.coarse_to_fine else None
        # As detect: with the noise estimated from the frames, the coarse pass and the motion
        # check take the window's provisional estimate (an upper bound).
        estimate = params.noise_sigma_grey is None
        provisional = None
        motion_params = params
        if estimate:
            provisional = noise.provisional_noise_sigma(stack, margin=self._margin)
            motion_params = replace(params, noise_sigma_grey=max(provisional, 1e-3))
        motion = _det._global_motion_px(stack, motion_params, coarse)
        too_fast = motion > params.max_image_motion_px
        if too_fast:
            height, width = self._shape
            n_phi = params.n_directions
            nan = np.full((n_phi, height, width), np.nan)
            d, se = nan, nan.copy()
            informative = np.zeros((n_phi, height, width), bool)
        else:
            due = self._flow_first is None or first - self._flow_first >= self.flow_every
            if due:
                self._estimate_flow(first, stack, half_res, motion_params, provisional)
            else:
                self._update_sums(first)
            fit = _det.fine_estimate(
                self._sums,
                tuple(range(k0, k1 + 1) for k0, k1 in self._sums_central),
                self._region,
                self._params,
                self._model,
                2,
            )
            d, se, informative = _masks.finish(
                fit["d"],
                fit["d_se"],
                fit["enough"],
                self._too_fast,
                params.significance,
                self._d_caution,
            )
        thresholds = dict(self._thresholds) if self._flow_first is not None else {}
        thresholds["measured_rms_motion"] = (motion, "px / frame")
        thresholds["flow_age_frames"] = (
            float(first - self._flow_first) if self._flow_first is not None else float("nan"),
            "frames",
        )
        labels = label_hazard(
            d, speed_m_per_frame=self._speed, levels=self._levels, informative=informative
        )
        detection = Detection(
            divergence=d,
            stderr=se,
            informative=informative,
            labels=labels,
            phis=params.phis.copy(),
            thresholds=thresholds,
            frames_used=len(_det.central_frames(n)),
        )
        ttc = time_to_contact_s(d, informative, self.fps)
        indices = grid_hazard_indices(
            labels, rows=GRID[0], cols=GRID[1], caution_weight=CAUTION_WEIGHT
        )
        return StreamWindow(
            first_frame=first,
            last_frame=first + n - 1,
            detection=detection,
            ttc_s=ttc,
            region_ttc_s=region_time_to_contact_s(ttc, labels, rows=GRID[0], cols=GRID[1]),
            hazard_indices=indices,
            steer=choose_section(indices),
            flow_first_frame=-1 if self._flow_first is None else self._flow_first,
            too_fast=bool(too_fast),
        )

    def _estimate_flow(
        self,
        first: int,
        stack: np.ndarray,
        half_res: np.ndarray,
        params: DetectorParams,
        provisional: float | None,
    ) -> None:
        """The batch's coarse pass on this window (and, with the noise estimated, its noise
        estimate along the coarse flow), then its accumulation of the window's sums. ``params``:
        the stream's, with the provisional noise when it is estimated."""
        n = self.window
        model = _det.error_model(params, n)
        too_fast = np.zeros(self._shape, dtype=bool)
        commutator = None
        if params.coarse_to_fine:
            flow = _det._coarse_flow(stack, params, model, params.coarse_levels, half_res)
            shift = _resample.rounded_shift(flow)
            too_fast = _masks.faster_than(flow, params.max_image_motion_px)
        else:
            shift = np.zeros((2, *self._shape), dtype=np.int32)
            flow = np.zeros((2, *self._shape), dtype=np.float32)
        if provisional is not None:
            # The fine pass's noise: the motion-compensated estimate along the coarse flow.
            sigma = noise.estimate_noise_sigma(
                stack, flow if params.coarse_to_fine else None, margin=self._margin
            )
            params = replace(params, noise_sigma_grey=max(sigma, 1e-3))
            model = _det.error_model(params, n)
            if params.coarse_to_fine and _det._COARSE_AGAIN:
                # As the batch: the coarse pass again with the estimate.
                flow = _det._coarse_flow(stack, params, model, params.coarse_levels, half_res)
                shift = _resample.rounded_shift(flow)
                too_fast = _masks.faster_than(flow, params.max_image_motion_px)
        if params.coarse_to_fine:
            # As the batch: the flow of a first fine pass on this window (shift kept), and the
            # fine pass's commutator terms along it.
            clipped = self._clipped(range(first, first + n))
            flow = _det._fine_flow(stack, params, model, shift, flow, self._margin, clipped=clipped)
            if _det._COMMUTATOR:
                commutator = _det.fine_commutator(
                    stack, params, model, shift, flow, self._margin, clipped=clipped
                )
        self._params, self._model = params, model
        self._commutator = commutator
        thresholds = _det.derived_thresholds(
            params, speed_m_per_frame=self._speed, levels=self._levels, n_frames=n
        )
        thresholds["working_scale"] = (1.0, "full-resolution px per working px")
        thresholds["noise_sigma_estimated"] = (
            float(provisional is not None),
            "1 if estimated from the frames",
        )
        if provisional is not None:
            thresholds["noise_sigma_provisional"] = (provisional, "grey level")
        self._thresholds = thresholds
        self._shift, self._flow, self._too_fast = shift, flow, too_fast
        # As the batch's _accumulate, from the frames filtered on arrival (the same values).
        self._region = _masks.sampling_region(shift, self._margin, self._half)
        self._sums_central = self._runs_at(first)
        self._sums = [self._contribution(*run, _middle(run)) for run in self._sums_central]
        self._flow_first = first

    def _clipped(self, frames: range) -> np.ndarray | None:
        """The clipped masks of stream frames ``frames``, rows-first ``(H, F, W)``, or None
        where none is set (as the batch's :func:`divergence.detector.clipped_mask`)."""
        masks = np.stack([self._clip[k % self._ring] for k in frames], axis=1)
        return masks if masks.any() else None

    def _contribution(
        self,
        k0: int,
        k1: int,
        centre: float,
        into: np.ndarray | None = None,
        subtract: bool = False,
    ) -> np.ndarray:
        """Block sums of the central frames k0..k1 (stream indices) under the held flow; with
        the changing flow's terms, the samples' times from frame ``centre`` (stream index).
        ``into``: running sums to add them to (``subtract``: to subtract them from), in place."""
        half = self._half
        idx = [k % self._ring for k in range(k0 - half, k1 + half + 1)]
        smoothed = np.stack([self._smoothed[j] for j in idx], axis=1)  # (H, F + 2 half, W)
        frames = np.arange(half, half + k1 - k0 + 1, dtype=np.int64)
        # The gradients of the central frames and of the frames before them (the batch's
        # selection_frames, in window indices: frame `half` is stream frame k0).
        gradient_frames, own, select, after = _det.selection_frames(frames)
        grad = [(k0 - half + int(j)) % self._ring for j in gradient_frames]
        gx = np.stack([self._gx[j] for j in grad], axis=1)
        gy = np.stack([self._gy[j] for j in grad], axis=1)
        # The times from ``centre`` (the window's middle: small, as the kernel's float32 row
        # sums need).
        tau = (
            (k0 - half + frames - centre).astype(np.float64) if self._params.changing_flow else None
        )
        return _det._accumulate_filtered(
            smoothed,
            gx,
            gy,
            frames,
            half,
            self._shift,
            self._flow,
            self._region,
            self._params,
            self._model.gradient_floor,
            2,
            noise_gradient_sigma=self._model.sigma_grad,
            commutator=self._commutator,
            gradient_index=own,
            select_index=select,
            select_next=after,
            clipped=self._clipped(range(k0 - half, k1 + half + 1)),
            tau=tau,
            out=into,
            subtract=subtract,
        )

    def _runs_at(self, first: int) -> list[tuple[int, int]]:
        """The (first, last) stream frames of each fine run of the window from ``first``."""
        return [(first + run.start, first + run.stop - 1) for run in self._runs]

    def _update_sums(self, first: int) -> None:
        for i, new in enumerate(self._runs_at(first)):
            self._sums[i] = self._moved(self._sums[i], self._sums_central[i], new)
            self._sums_central[i] = new

    def _moved(self, sums: np.ndarray, old: tuple[int, int], new: tuple[int, int]) -> np.ndarray:
        """One run's block sums moved from the central frames ``old`` to ``new``: the frames
        that enter added, those that leave subtracted (a rebuild after a long gap)."""
        if new == old:
            return sums
        # Frames entering (after the old last) and leaving (before the new first).
        enter = (max(old[1] + 1, new[0]), new[1])
        leave = (old[0], min(old[1], new[0] - 1))
        oldest_kept = self._n_pushed - self._ring
        changed = (enter[1] - enter[0] + 1) + max(0, leave[1] - leave[0] + 1)
        if new[0] - self._half < oldest_kept:
            raise AssertionError("the filtered-frame ring lost a frame of the window")
        if leave[0] - self._half < oldest_kept or changed >= new[1] - new[0] + 1:
            # A long gap (windows without information between): rebuild under the held flow.
            return self._contribution(*new, _middle(new))
        # With the changing flow's terms every sum's times are from the run's middle.
        centre = _middle(new)
        if self._params.changing_flow:
            _accumulation.recentre_times(sums, centre - _middle(old), in_place=True)
        # Added and subtracted in place, image row by image row (no array per frame).
        self._contribution(*enter, centre, into=sums)
        if leave[1] >= leave[0]:
            self._contribution(*leave, centre, into=sums, subtract=True)
        return sums


def _middle(frames: tuple[int, int]) -> float:
    """The middle of the central frames ``frames[0] .. frames[1]`` (stream indices)."""
    return 0.5 * (frames[0] + frames[1])


# ----------------------------------------------------------------------------- command line


class InputError(ValueError):
    """Bad input to the command: reported as one line, exit status 2."""


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")


@dataclass(frozen=True)
class _Source:
    """Frames of the input: an iterator of BGR uint8 images, its rate and its length if known."""

    kind: str  # "video", "folder" or "glob"
    frames: Iterator[np.ndarray]
    fps: float | None  # [frames / s] the video's own rate, None for images
    count: int | None  # frames, if known in advance


def _image_frames(paths: list[Path]) -> Iterator[np.ndarray]:
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"cannot read image {path} (not an image file OpenCV reads)")
        yield image


def _video_frames(capture: cv2.VideoCapture) -> Iterator[np.ndarray]:
    try:
        while True:
            ok, image = capture.read()
            if not ok:
                return
            yield image
    finally:
        capture.release()


def open_source(text: str) -> _Source:
    """The input named by ``text``: a video file, a folder of images (sorted by name), or a glob."""
    path = Path(text)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"folder {path} holds no image files ({', '.join(IMAGE_SUFFIXES)})")
        return _Source("folder", _image_frames(files), None, len(files))
    if path.is_file():
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise InputError(f"OpenCV cannot open {path} as a video")
        fps = capture.get(cv2.CAP_PROP_FPS)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        return _Source(
            "video",
            _video_frames(capture),
            float(fps) if math.isfinite(fps) and fps > 0 else None,
            count if count > 0 else None,
        )
    if any(c in text for c in "*?["):
        files = sorted(Path(p) for p in globlib.glob(text) if Path(p).is_file())
        if not files:
            raise InputError(f"the glob {text!r} matches no files")
        return _Source("glob", _image_frames(files), None, len(files))
    raise InputError(f"input {text} does not exist (expected a video file, a folder or a glob)")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must be WxH in pixels, e.g. 320x210, got {text!r}") from None
    if w < 1 or h < 1:
        raise InputError(f"--size must be positive, got {text!r}")
    return w, h


def fitted_size(width: int, height: int, box: tuple[int, int] | None) -> tuple[int, int]:
    """The input's size scaled to fit ``box`` (W, H) keeping the aspect (or unchanged)."""
    if box is None:
        return width, height
    scale = min(box[0] / width, box[1] / height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def camera_matrix(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K with square pixels, the principal point at the image centre, horizontal FOV hfov_deg."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# Overlay colours (BGR) and opacity per label: the paper's white danger, grey caution, black safe;
# no information is left as it is, so it can be told from safe.
_OVERLAY = {3: ((255, 255, 255), 0.6), 2: ((128, 128, 128), 0.6), 1: ((0, 0, 0), 0.4)}


def overlay_frame(image: np.ndarray, result: StreamWindow | None) -> np.ndarray:
    """The frame with its hazard map blended in, the 3 x 3 grid, the steering arrow and the
    central section's time to contact (BGR uint8)."""
    out = image.astype(np.float32)
    h, w = image.shape[:2]
    if result is not None:
        labels = result.detection.labels
        for code, (colour, alpha) in _OVERLAY.items():
            mask = labels == code
            out[mask] = (1.0 - alpha) * out[mask] + alpha * np.asarray(colour, np.float32)
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    grid = (0, 200, 255)
    for x in (round(w / 3), round(2 * w / 3)):
        cv2.line(out, (x, 0), (x, h - 1), grid, 1)
    for y in (round(h / 3), round(2 * h / 3)):
        cv2.line(out, (0, y), (w - 1, y), grid, 1)
    scale = max(0.35, h / 500.0)
    if result is None:
        _label(out, "filling the window", scale)
        return out
    col = result.steer[1]
    start = (w // 2, h - 6)
    end = (round((col + 0.5) * w / 3), round(h * 0.6))
    cv2.arrowedLine(out, start, end, (0, 255, 0), 2, tipLength=0.25)
    ttc = result.region_ttc_s[1, 1]
    text = "TTC -" if not np.isfinite(ttc) else f"TTC {ttc:.1f} s"
    if result.too_fast:
        text = "too fast"
    _label(out, text, scale)
    return out


def _label(image: np.ndarray, text: str, scale: float) -> None:
    """Green text on a black box in the top-left corner (readable over white danger)."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(image, (2, 2), (8 + tw, 8 + th + base), (0, 0, 0), -1)
    cv2.putText(image, text, (5, 5 + th), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 255, 0), 1)


def window_record(result: StreamWindow, fps: float) -> dict:
    """One line of windows.jsonl."""
    labels = result.detection.labels
    steer_names = {0: "left", 1: "straight", 2: "right"}
    return {
        "first_frame": result.first_frame,
        "last_frame": result.last_frame,
        "time_s": result.last_frame / fps,
        "danger_fraction": float(np.mean(labels == 3)),
        "caution_fraction": float(np.mean(labels == 2)),
        "informative_fraction": float(np.mean(labels != 0)),
        "region_ttc_s": [
            [None if not np.isfinite(v) else float(v) for v in r] for r in result.region_ttc_s
        ],
        "region_danger_fraction": _region_fractions(labels, 3),
        "steer": {
            "row": result.steer[0],
            "col": result.steer[1],
            "direction": steer_names.get(result.steer[1], str(result.steer[1])),
        },
        "too_fast": result.too_fast,
        "noise_sigma_grey": _threshold(result, "noise_sigma_grey"),
    }


def _threshold(result: StreamWindow, name: str) -> float | None:
    value = result.detection.thresholds.get(name)
    return None if value is None or not np.isfinite(value[0]) else float(value[0])


def _region_fractions(labels: np.ndarray, code: int) -> list[list[float]]:
    from divergence.hazard import section_edges

    rows, cols = section_edges(labels.shape[0], GRID[0]), section_edges(labels.shape[1], GRID[1])
    return [
        [
            float(np.mean(labels[rows[i] : rows[i + 1], cols[j] : cols[j + 1]] == code))
            for j in range(GRID[1])
        ]
        for i in range(GRID[0])
    ]


def summary_figure(records: list[dict], path: Path, title: str) -> None:
    """TTC and danger fraction over time, per 3 x 3 section (PNG at ``path``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["time_s"] for r in records])
    names = ("top", "middle", "bottom"), ("left", "centre", "right")
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i in range(GRID[0]):
        for j in range(GRID[1]):
            ttc = [r["region_ttc_s"][i][j] for r in records]
            ttc = np.array([np.nan if v is None else v for v in ttc])
            danger = np.array([r["region_danger_fraction"][i][j] for r in records])
            style = dict(
                color=f"C{j}", linestyle=("-", "--", ":")[i], lw=2 if (i, j) == (1, 1) else 1
            )
            label = f"{names[0][i]} {names[1][j]}"
            axes[0].plot(t, ttc, label=label, **style)
            axes[1].plot(t, danger, **style)
    axes[0].set_ylabel("time to contact [s]\n(most dangerous part)")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("danger fraction")
    axes[1].set_xlabel("time of the window's last frame [s]")
    axes[0].legend(fontsize=7, ncol=3)
    axes[0].set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be positive, got {value!r}")


def run(args: argparse.Namespace) -> dict:
    """The command's work (``main`` parses and reports errors); returns a short summary."""
    if args.window < 5:
        raise InputError(f"--window must be at least 5 frames, got {args.window}")
    if args.stride < 1:
        raise InputError(f"--stride must be at least 1 frame, got {args.stride}")
    _positive("--fps", args.fps)
    _positive("--danger-ttc-s", args.danger_ttc_s)
    _positive("--caution-ttc-s", args.caution_ttc_s)
    _positive("--noise-grey", args.noise_grey)
    if not (math.isfinite(args.hfov_deg) and 0 < args.hfov_deg < 180):
        raise InputError(f"--hfov-deg must be between 0 and 180 degrees, got {args.hfov_deg}")
    if args.caution_ttc_s < args.danger_ttc_s:
        raise InputError(
            f"--caution-ttc-s ({args.caution_ttc_s}) must be at least --danger-ttc-s "
            f"({args.danger_ttc_s})"
        )
    box = _parse_size(args.size) if args.size else None
    source = open_source(args.input)
    fps = args.fps if args.fps is not None else source.fps
    if fps is None:
        raise InputError(
            f"--fps is required for a {source.kind} of images (a video gives its own rate; "
            "this one gave none)"
        )
    if source.count is not None and source.kind != "video" and source.count < args.window:
        raise InputError(
            f"{args.input} has {source.count} frames, fewer than the window of {args.window}"
        )
    # Without --noise-grey the noise is estimated from the frames (with each coarse flow).
    params = DetectorParams(noise_sigma_grey=args.noise_grey)
    levels = TimeToContactLevels(danger_ttc_s=args.danger_ttc_s, caution_ttc_s=args.caution_ttc_s)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tmp = {
        name: out / f".{name}.{os.getpid()}.tmp{Path(name).suffix}"
        for name in ("overlay.mp4", "windows.jsonl", "summary.png")
    }
    writer = None
    records: list[dict] = []
    try:
        from tqdm import tqdm

        started = time.perf_counter()
        detector = None
        size = None
        latest = None
        n_frames = 0
        with tmp["windows.jsonl"].open("w") as jsonl:
            bar = tqdm(
                source.frames,
                total=source.count,
                unit="frame",
                file=sys.stderr,
                disable=args.no_progress,
            )
            for image in bar:
                h0, w0 = image.shape[:2]
                if size is None:
                    size = (w0, h0)
                    width, height = fitted_size(w0, h0, box)
                    k_matrix = camera_matrix(width, height, args.hfov_deg)
                    detector = StreamingDetector(
                        k_matrix,
                        fps=fps,
                        window=args.window,
                        stride=args.stride,
                        params=params,
                        levels=levels,
                    )
                    fourcc = cv2.VideoWriter_fourcc(*"mp4v")
                    writer = cv2.VideoWriter(str(tmp["overlay.mp4"]), fourcc, fps, (width, height))
                    if not writer.isOpened():
                        raise InputError(f"OpenCV cannot write an mp4 video into {out}")
                elif (w0, h0) != size:
                    raise InputError(
                        f"frame {n_frames} is {w0} x {h0}, the first frame was "
                        f"{size[0]} x {size[1]} (frames must not change size)"
                    )
                if (width, height) != (w0, h0):
                    image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
                grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                result = detector.push(grey)
                n_frames += 1
                if result is not None:
                    latest = result
                    record = window_record(result, fps)
                    records.append(record)
                    jsonl.write(json.dumps(record) + "\n")
                writer.write(overlay_frame(image, latest))
            bar.close()
        if n_frames < args.window:
            raise InputError(
                f"{args.input} has {n_frames} frames, fewer than the window of {args.window}"
            )
        writer.release()
        writer = None
        elapsed = time.perf_counter() - started
        sigmas = [r["noise_sigma_grey"] for r in records if r["noise_sigma_grey"] is not None]
        noise = float(np.median(sigmas)) if sigmas else float("nan")
        noise_source = "--noise-grey" if args.noise_grey is not None else "estimated, median"
        title = (
            f"{Path(args.input).name}: {n_frames} frames at {fps:g} fps, {width} x {height}, "
            f"window {args.window}, stride {args.stride}\nnoise {noise:.3g} grey "
            f"({noise_source}); danger < "
            f"{args.danger_ttc_s:.3g} s, caution < {args.caution_ttc_s:.3g} s"
        )
        summary_figure(records, tmp["summary.png"], title)
        for name, path in tmp.items():
            path.replace(out / name)
    finally:
        if writer is not None:
            writer.release()
        for path in tmp.values():
            path.unlink(missing_ok=True)
    rate = n_frames / elapsed if elapsed > 0 else float("inf")
    return {
        "frames": n_frames,
        "windows": len(records),
        "seconds": elapsed,
        "frames_per_second": rate,
        "noise_sigma_grey": noise,
        "noise_source": noise_source,
        "size": [width, height],
        "fps": fps,
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m divergence.stream",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("input", help="a video file, a folder of images (sorted by name), a glob")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="[frames / s] frame rate (default: the video's; required for images)",
    )
    parser.add_argument("--window", type=int, default=24, help="[frames] per window (>= 5)")
    parser.add_argument("--stride", type=int, default=1, help="[frames] between windows (>= 1)")
    parser.add_argument(
        "--danger-ttc-s",
        type=float,
        default=TimeToContactLevels().danger_ttc_s,
        help="[s] time to contact below which a pixel is danger",
    )
    parser.add_argument(
        "--caution-ttc-s",
        type=float,
        default=TimeToContactLevels().caution_ttc_s,
        help="[s] time to contact below which a pixel is caution",
    )
    parser.add_argument(
        "--size",
        default=None,
        help="[px] WxH to fit the frames into, keeping the aspect (default: the input's size)",
    )
    parser.add_argument(
        "--hfov-deg", type=float, default=60.0, help="[deg] horizontal field of view (intrinsics)"
    )
    parser.add_argument(
        "--noise-grey",
        type=float,
        default=None,
        help="[grey levels] per-pixel image noise std (default: estimated from the frames)",
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (for scripts and pipelines)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; on bad input print one error line and return 2."""
    args = _parser().parse_args(argv)
    cv2.setNumThreads(1)
    # FFmpeg's own log lines would come before ours on a file it cannot read; the error says it.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    try:
        summary = run(args)
    except ValueError as error:  # InputError, and the detector's own checks
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"python -m divergence.stream: error: {message}", file=sys.stderr)
        return 2
    print(
        f"{summary['frames']} frames, {summary['windows']} windows in {summary['seconds']:.1f} s: "
        f"{summary['frames_per_second']:.1f} frames / s; noise {summary['noise_sigma_grey']:.3g} "
        f"grey ({summary['noise_source']}); wrote {args.out}/overlay.mp4, windows.jsonl, "
        "summary.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
