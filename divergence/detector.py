r"""The directional-divergence detector (Nelson & Aloimonos 1989, Sec. II end and Sec. III).

It sees grey frames only. For each principal direction phi (``n_directions`` over [0, pi)) it
estimates ``D_phi`` (1 / frame) from the flow projected on ``e_phi = (cos phi, sin phi)`` at the
pixels whose gradient lies within ``bin_tolerance_deg`` of ``e_phi``, accumulates this sparse data
over all frames, and labels hazards with the shared rule :func:`divergence.hazard.label_hazard`.

Method (docs/design.md §4, with the refinements argued and measured below)
--------------------------------------------------------------------------
Each refinement of the paper's method has a name, used for it everywhere (docstrings, comments,
docs/detector.md): the derivative-of-Gaussian gradients and the 5-frame temporal stencil (step
1), the integer-shift coarse-to-fine (2), the estimated across-flow (3), the accumulated moments
and the block offset moments (4), the window-affine across-flow (5), the errors-in-variables
correction (6), the photometric normalisation (7), the smoothing / motion commutator (8), the
selection by the neighbouring frames' gradient (9), the flow from a first fine pass (10), the
camera pixel's blur (11), the clipped samples dropped (12), the changing flow's terms (13), the
halves' test (14), the accelerating flow's terms (15) and the commutator's A from D (16). A
measurement "X -> Y" is an
ablation: the detector without the refinement named, then with it, on the sequences named,
unless the step says otherwise (an exact flow in place of an estimated one, say); the
calibration study measures them
(``python -m divergence.calibration [--full]``, docs/detector.md).

1. Derivative-of-Gaussian gradients and the 5-frame temporal stencil. Each frame ``I_k`` is
   smoothed, ``S_k = h * I_k`` (Gaussian, ``smoothing_sigma_px``). The spatial gradient g is the
   derivative-of-Gaussian of ``I_k`` (Scharr after the Gaussian attenuates wavenumber k by a
   further ``sin(k) / k``, which made the flow ``-S_t / g`` 5 % too large at full resolution and
   19 % at half resolution; the Gaussian derivative has exactly the attenuation of the temporal
   difference). The temporal derivative ``S_t`` is the 5-frame central stencil
   ``(8 (S_{k+1} - S_{k-1}) - (S_{k+2} - S_{k-2})) / 12`` at the central frames k = 2 .. N-3 (for
   a motion of r px its relative error is ``(k r)^4 / 30`` instead of the 3-frame stencil's
   ``(k r)^2 / 6``; on a translating texture at 1 px / frame the rms error of D is 1.2e-3 / frame
   with the 3-frame stencil and 3.3e-4 / frame with the 5-frame one). With 3 or 4 frames the
   3-frame stencil at k = 1 .. N-2 is used. :func:`central_frames` gives the frames, for the
   ground truth to be accumulated over.
2. Integer-shift coarse-to-fine. A first pass of steps 3-4 on the frames reduced once by
   ``cv2.pyrDown`` gives a local mean flow ``w`` (the per-direction offsets ``a_phi = e_phi . w``
   combined by weighted least squares, upsampled). The fine pass samples frame k+m at
   ``x + m round(w)``: an integer shift, so exact (cv2.remap quantises sub-pixel positions to
   1/32 px, which on a static texture with a 0.1 px warp gave D errors of 1e-4 / frame, and a 29 %
   bias near the focus of expansion); only the residual motion ``u - round(w)``, at most about
   0.5 px, is linearised. The coarse pass uses every other central frame (it only places the
   shift); where its fit has too little data (the border) the flow is filled by normalised
   convolution over a wider window. With ``coarse_levels`` > 1 the coarse pass is itself shifted
   by a coarser one, recursively.
3. Estimated across-flow. In bin phi (gradient within ``bin_tolerance_deg`` of e_phi) brightness
   constancy, linearised about the shift, reads ``y = g_e f + g_p c`` with
   ``y = g_e (e . s) + g_p (e_perp . (s - w)) - S_t`` (s the integer shift), ``f = e_phi . u`` the
   projected flow, g_e and g_p the gradient along and across e_phi, and c the across-flow left
   after the smooth flow w. c is estimated (a constant per window), not ignored. Ignoring it
   leaves the bin error ``c tan(Delta)`` in every sample (Delta the angle between gradient and
   e_phi; ``|c| tan(delta)`` at worst); it is zero-mean but tied to the texture, so it does not
   average over frames when the texture moves slowly: a 0.1 px / frame translation gave D errors
   of 7.7e-4 / frame with c ignored and 1e-5 with c estimated. (The normal flow
   ``sign(n . e) u_n`` of docs/design.md §4 step 3 has the error ``f (cos Delta - 1) + c sin
   Delta``, a bias of up to ``|flow| sin(delta)``.)
4. Estimate: accumulated moments and block offset moments. Least squares of
   ``y = g_e (a + b_x (x - x_p) + b_y (y - y_p)) + g_p c`` over a ``window_px`` square about each
   pixel p and over all central frames (in the fine pass the across-flow is affine too, step 5)
   (in flow units this is the fit of ``f`` with weights ``g_e^2``, and the residual is in grey
   levels, homoscedastic for the noise). ``D_phi = b_x cos phi + b_y sin phi``, the slope of the
   projected flow along phi, the paper's ``D_phi f = d f_phi / d r_phi``; a, the slope across phi
   and c are nuisance parameters. Pixel coordinates do not change between frames, so only
   per-pixel sums over frames of ``g_e^2, g_e g_p, g_p^2, g_e y, g_p y, y^2`` and the count are
   kept (the accumulated moments, in place of a fit per frame: the moment images are
   box-filtered once, after the accumulation; the paper's "accumulating this sparse, approximate
   data over time"). For speed the sums are added over 2 x 2 pixel blocks first, the fit runs on
   the block grid and its results are interpolated back to the pixels. Each block also keeps the
   moments of its samples' offsets (dx, dy = +-0.5 px) from its centre, ``sum A dx``,
   ``sum A dy`` (and ``sum A dx dy`` for the weights), so that the window sums of ``A x^i y^j``
   are those of every sample at its own position (the block offset moments; without them, the
   samples placed at the block centre, each sample has an error ``b . delta``, b the slope, that
   is the same in every frame where the texture moves slowly: brick zooming at 0.005 / frame, rms
   z 0.91 without and 0.65 with them, at 0.015 / frame 1.51 and 1.04). ``pyramid_level`` > 0 runs
   everything on a pyrDown copy (faster, coarser; not the default, see docs/detector.md). The
   filtering (:mod:`divergence._filters`), the accumulation (:mod:`divergence._accumulation`), the
   fit (:mod:`divergence._fit`) and the per-pixel passes (:mod:`divergence._resample`,
   :mod:`divergence._masks`) run in compiled kernels, each tested against a numpy statement of its
   definition (speed: docs/detector.md).
5. Window-affine across-flow (fine pass). The term ``g_p (e_perp . (s - w))`` of y assumes the
   across-flow is the coarse flow w; what w misses is the across residual ``delta(x)``, and a
   constant c removes only its mean over the window. Its variation across the window, tied to the
   texture through the coarse fit, enters every frame alike, ``g_p (delta(x) - c)``, and leaks
   into the slope wherever ``sum g_e g_p (x - x_p)^2`` is not zero (edges not aligned with a bin
   centre). Measured in the calibration study (:mod:`divergence.calibration`, 1 grey level), with
   a constant c: with w replaced by the exact flow the tails vanished (portrait, roll 0.3 deg /
   frame: rms z 1.36 with the coarse w, 0.60 with the exact flow); with ``c`` affine (two more
   nuisance parameters, 6 in all; dof ``n - 6``) the coarse w gives the same (0.65). The fit
   needs no new accumulated sums: the window sums of the block sums ``g_e g_p``, ``g_p^2``,
   ``g_p y`` times 1, x, y, x^2, x y, y^2 (26 moment images instead of 16); the across block is
   eliminated by its Schur complement. The coarse pass, which only places the shift, keeps the
   constant c. The two terms cost precision where the across-flow is constant (dof and a larger
   standard error: at 4 grey levels the informative fraction fell by up to 8 points), so with
   ``across_flow_test`` (default) each window keeps them only where they lower the residual sum
   of squares by more than Akaike's penalty, 2 per parameter, ``rss_4 - rss_6 > 2 x 2 C s^2``
   (under a constant across-flow the drop is ``C s^2`` times a chi-square of 2 degrees of
   freedom, the correlation factor C of the error model scaling the samples' noise), and takes
   the constant across-flow fit of the same window sums elsewhere. Measured (full calibration
   grid, 720 cells): with the flow from a first fine pass (step 10) the informative fraction at 4
   grey levels on bark and stone rises by 5-9 points (bark tilting 0.624 -> 0.705, the paper's
   reconstruction 0.699), the two cells that miss stay the two that miss, and none newly
   misses; the constant across-flow everywhere gives the same informative fraction but 15 misses
   (the two layers: the across-flow changes across a motion boundary). With the coarse flow in
   these terms (before step 10) the same test raised the misses from 103 to 138.
6. Errors-in-variables correction. The regressors are the noisy gradient ``g + nu`` (nu: noise,
   std sigma_g per component), and y holds the shift term ``(g + nu) . s`` while the shifted
   stencil sees the true ``g . (u - s)``: so ``y = (g + nu)_e f + (g + nu)_p c - nu . r - tau``
   exactly (to first order), r = u - s the residual motion, tau the temporal noise. The term
   ``-nu . r`` correlates with the regressors: ``E[sum g_e y]`` falls short by
   ``sigma_g^2 sum r_e`` (and the across sum by ``sigma_g^2 sum r_p``), a bias of
   ``-r sigma_g^2 / g_e^2`` in the flow that varies with the local gradient strength, so it
   reaches the slope. The accumulation adds ``sigma_g^2 r`` per sample, with r = w - s from the
   coarse flow. Measured (calibration study, 4 grey levels, D = 0), danger without and with the
   correction: 1.2 -> 0.3 % (brick, translating), 1.9 -> 0.6 % and 2.8 -> 1.2 % (portrait,
   translating and rolling). What is left with the correction alone comes from the gradient
   floor and the bin, which favour noise along g (the selection by the neighbouring frames'
   gradient, step 9, removes it).
7. Photometric normalisation: light that changes (``photometric_normalisation=True``, off by
   default: it about doubles the detector's time). A gain ``G_k(x)``, affine over the image per
   frame pair, is measured after the coarse pass from the motion-compensated frame differences
   and divided out before the fine pass (:mod:`divergence.photometric`, derivation there), three
   times over (the coarse flow absorbs about 16 % of a brightness change, so each pass leaves a
   sixth of what it found); a given noise std is scaled by ``max 1 / G``. Measured on the study's
   D = 0 cells at 1 grey level (stone, portrait; +1 %/frame gain, +-2 % flicker at a period of 6
   frames, a ramp growing by 1 % of the width per frame): danger 0.1-72 % and caution 0.4-37 %
   without it, at most 0.01 % and 0.05 % with it, coverage at 3 standard errors 0.996-1.0.
8. Smoothing / motion commutator. Smoothing and motion do not commute. For a flow with gradient A
   (locally affine), ``h * (u . grad I) = u . grad S + sigma^2 A : Hess S`` (the Gaussian's
   ``x h = -sigma^2 grad h``), so the smoothed frames obey
   ``S_t + u . grad S = -sigma^2 A : Hess S``, a term tied to the texture and the same at every
   frame. The fine pass adds ``sigma^2 A : Hess S`` back to S_t, with A the central differences
   of the coarse flow and the Hessian the 5-point central differences of the smoothed gradients,
   ``(8 (g_{+1} - g_{-1}) - (g_{+2} - g_{-2})) / 12``: a 3-point difference ``(g_{+1} - g_{-1}) /
   2`` has the response ``sin(k) / k`` of the exact derivative's (16 % short at 1 rad / px, where
   the smoothed gradients' energy lies), the 5-point one ``sin(k) (4 - cos k) / (3 k)``, about
   ``1 - k^4 / 30`` (3 % at 1 rad / px); it is exact for a brightness quartic in x and y. (For an
   affine flow and a Gaussian blur the identity above is exact; what the 3-point Hessian missed
   came back as a shortfall of the commutator. Measured, 3-point -> 5-point, here and in the gain
   regression of :mod:`divergence.photometric`: coverage at 3 stderr at 0.5 grey, the portrait
   zooming at 0.015 / frame 0.990 -> 0.993, the wall zooming at 0.005 / frame under the flicker
   0.986 -> 0.993; noise-free brick zooming at 0.015 / frame, the bias of D without the camera
   pixel's blur -2.2e-5 -> -1.1e-5 / frame and with it -1.0e-5 -> +1.9e-6; full calibration grid,
   cells missing a target 10 -> 5 of 720, none that met every target misses one.)
   Measured (1 grey level), coverage at 3 stderr without and with the commutator: brick zooming
   at 0.005 / frame 0.944 -> 0.986, at 0.015 / frame 0.878 -> 0.946; bark 0.995 -> 0.999. The
   camera's own blur adds its second moment to sigma^2 (the camera pixel's blur, step 11). A is
   the coarse flow's gradient averaged over the fit's window (the gradient of the window's affine
   flow): per-pixel central differences of the coarse flow carry its texture-tied errors into
   every frame alike (measured, per-pixel A against window-averaged A, 0.5 grey: brick zooming at
   0.015 / frame, coverage at 3 stderr 0.952 -> 0.966, the exact A gives 0.982; wall rolling at
   0.5 deg / frame, 1 grey, 0.978 -> 0.992; full calibration grid, cells missing a target 125 ->
   103 of 720).
9. Selection by the neighbouring frames' gradient: a selection independent of the regressors'
   noise. The errors-in-variables correction (step 6) is the expectation of
   ``sum g_e (nu . r)`` over the noise, ``sigma_g^2 sum r_e``, only if the samples are kept and
   binned independently of nu. Kept by ``|g + nu| >= g_min`` and binned by the direction of
   ``g + nu``, they are not: where the texture is weak (flat faces) the kept samples are those
   whose noise is large along their gradient, ``E[(g + nu)_e nu_e | kept] >> sigma_g^2``, their
   flow is pulled towards the integer shift, ``f -> e . s``, and the pull changes across a
   window with the share of such samples: a false slope of about ``|r| / L``. So the gradient
   that decides the floor and the bin is another one: the mean of frame k-1's gradient at
   ``x - s`` and frame k+1's at ``x + s`` (the texture at -r and +r from the sample, so its mean
   is the sample's own to second order in r), whose noise is independent of frame k's (other
   frames) and of the temporal derivative's (a smoothed value and the smoothed gradient at the
   same point are uncorrelated, hence independent for Gaussian noise). The products still use
   frame k's own gradient. The mean of two frames has noise ``sigma_g / sqrt(2)``, so its floor
   is ``k sigma_g / sqrt(2)`` (the same Rayleigh exceedance). Measured (calibration study),
   selection by frame k's own gradient against the neighbouring frames': the wall translating at
   0.8 px / frame at 4 grey levels, danger 7.5 -> 0 %, coverage at 3 stderr 0.856 -> 1.000; full
   grid, cells missing a target 187 -> 125 of 720 (both with the per-pixel A of step 8). The
   single frame k-1 (half the gathers) gave 131, and raised the rms D of a noise-free 2.5 px /
   frame translation by 30 % (the texture at -r only); the pair leaves it within 20 %.
10. Flow from a first fine pass. Three terms of the fine pass use a flow beyond the integer shift:
   the across-flow ``g_p (e_perp . (s - w))`` (step 3; the window-affine across-flow of step 5 takes
   out only the window-affine part of w's error), the errors-in-variables correction (step 6) and
   the commutator's A (step 8). With w the coarse (half-resolution) flow their error is the coarse
   flow's own: it linearises the whole motion at half resolution (no shift at its level), with
   constant across-flow, on every other frame, and its texture-tied error is the same in every
   frame. Measured (calibration study, 0.5 grey, the coarse flow against the exact one in these
   terms): stone rolling at 0.5 deg / frame, coverage at 3 stderr 0.983 -> 1.000 (the across term),
   brick zooming at 0.015 / frame 0.966 -> 0.987 (the commutator: the coarse flow's window-averaged
   gradient has an rms error of 1.0e-3 / frame there, 7 % of A; 1.9e-3 on the wall), the integer
   shift from the exact flow changing nothing. So a first fine pass (:func:`_fine_flow`) runs on the
   same shift and filtered frames: the fine accumulation of every other central frame (with the
   coarse flow in these terms), the constant across-flow fit on 4 x 4-pixel blocks (the accumulation
   pooled by 4, each sample at its own offset from the block's centre; a window of 5 blocks, 20 px;
   a quarter of the fit's cost, and on the cells below as good as or better than the fit on 2 x 2
   blocks), and its offsets ``a_phi`` combined into a flow as in the coarse pass (the
   data-sufficiency count scaled by the share of frames used, so the same density of samples
   suffices); the fine pass then takes that flow in all three terms (the shift, hence the sampling
   region and the samples, are the coarse pass's). Its error, measured against the exact flow,
   coarse flow -> first fine pass's flow: brick zooming at 0.015 / frame, flow rms 0.0185 -> 0.0024
   px / frame, A 1.0e-3 -> 1.4e-4 / frame; stone rolling at 0.5 deg / frame, 0.0060 -> 0.0008 px /
   frame. With the photometric normalisation the last two gain measurements use it too
   (:mod:`divergence.photometric`: the flow's error reads as a gain), with its commutator. Full
   calibration grid (720 cells; docs/detector.md), cells missing a target without and with the first
   fine pass: 103 -> 20 (16 with the gain's commutator taking pyrDown's blur into account,
   :mod:`divergence.photometric`); no cell that meets every target without it misses one with it.
   Cost: one more accumulation of half the frames and a constant across-flow fit (docs/detector.md,
   speed). Only credible offsets enter that flow (:func:`_credible_offsets`): the coarse-to-fine
   step leaves the fine pass at most the residual motion about the shift s (step 1,
   :func:`residual_motion_px`), so an offset with ``|a_phi - e_phi . s|`` beyond it by more than
   ``significance`` of its standard errors is a degenerate window's, and that direction is left
   out there (the flow then comes from the other directions, or the neighbouring blocks). Found
   with the study's cells seeded by the cell: brick rolling at 0.5 deg / frame at 4 grey levels
   had one window at -64 +- 3.8 px / frame where the flow is -0.41, and its flow and gradient in
   the three terms gave coverage at 3 stderr 0.966 and 2.1 % false danger (0.9997 and none with
   the check). It leaves out 0-1.2 % of the directions' blocks on six of the study's sequences
   (517 of its 816 cells moved, by at most 0.0025 in coverage at 3 stderr but for that one), and
   the outputs are unchanged wherever it leaves out none.
11. The camera pixel's blur in the commutator. The identity of step 8 holds for the whole blur
   between the scene's image and the smoothed frame, and a camera pixel integrates over its area:
   a 1 px box, second moment 1 / 12 px^2 per axis, beside the smoothing's sigma^2 = 1 (the
   calibration study's frames are area-averaged, the rig's renderer averages 2 x 2 sub-pixels).
   ``pixel_blur_px2`` (default 1 / 12; 0 for point sampling) is added:
   ``sigma^2 -> sigma^2 + pixel_blur_px2`` in the commutator (:func:`commutator_sigma_px`; after
   ``pyramid_level`` pyrDown steps it is carried through their binomial kernels), and in the
   gain regression (:mod:`divergence.photometric`). Measured without and with it: brick zooming
   at 0.015 / frame, noise-free, rms error of D 1.41e-4 -> 1.13e-4 / frame (bias -2.3e-5 ->
   -1.2e-5); full calibration grid, cells missing a target 16 -> 12 (brick zooming at 0.015 /
   frame at 0.5 grey: coverage at 3 stderr 0.980 -> 0.991), none that meets every target without
   it misses one with it (these with the 3-point Hessian, which the extra blur partly made up
   for). With the 5-point Hessian of step 8 that cell meets the target either way (0.998
   without, 0.997 with the pixel's blur, noise seed 7), and the noise-free error of D is least
   near the derived 1 / 12: brick zooming at 0.015 / frame, rms 1.10e-4, 0.996e-4, 0.943e-4,
   0.952e-4 / frame at 0, 1 / 24, 1 / 12, 1 / 8 px^2 (bias -1.1e-5, -4.5e-6, +1.9e-6,
   +8.3e-6), bark 4.66e-5, 4.44e-5, 4.36e-5, 4.45e-5.

12. The clipped samples dropped. An 8-bit sensor clips at 0 and 255: there the brightness is not
   the scene's, brightness constancy does not hold, and no gain normalisation restores it (a
   1 %/frame gain takes the portrait photograph's highlights past 255: 3.2 % of its pixels
   clipped in some frame). With 8-bit frames (``drop_clipped``, default on) a sample of frame k
   at x is dropped when, for a stencil offset m, frame k + m has a clipped pixel within the
   filters' radius ``ceil(3 sigma)`` of ``x + m s`` (the smoothed value and the gradients there
   see it; :func:`clipped_mask`); the coarse pass, which only places the shift, keeps them.
   Float frames have no known range and keep every sample, and so does ``pyramid_level`` > 0,
   whose samples average many pixels (the mask carried through pyrDown's support dropped
   nearly all samples where clipping is scattered: an approach with 4.4 % of its pixels
   clipped, informative fraction 0.71 -> 0.03 at level 1, 0.86 -> 0.82 at level 0). Measured
   (calibration study, 0.5 grey): the portrait zooming at 0.005 / frame under the gain, coverage at
   3 stderr 0.989 -> 0.997, at 0.015 / frame without a gain 0.993 -> 0.997; full grid, cells missing
   a target 4 -> 2 of 720, none down by more than 0.0003; the cost: informative pixels on the
   portrait at 4 grey levels, where the noise itself clips, 2.3 points (median) and 6.4 at worst, at
   most 0.6 on the procedural families.
13. The changing flow's terms (``changing_flow``, default on). The fit of step 4 takes one flow
   per window for all frames, but an approach's flow grows during the sequence: at a constant
   forward speed the flow at a pixel grows by ``D^2 (x - x_c)`` per frame, while the texture that
   carries the samples moves across the window, so the fit read the growth in time as a slope in
   space (an exact approach to a plane at 0.35 m, 3 mm / frame, bark, 1 grey level: coverage at 3
   stderr 0.643 and median relative error 6.3 %, against 1.000 and 0.7 % for a zoom at the same
   mean D, whose flow does not change; the exact change of the flow subtracted from the samples'
   y gave 1.000 and 0.7 % again). So the fine fit may give the projected flow and the across-flow
   a time slope each, ``f = a + b . X + a_t tau`` and ``c = c0 (+ c . X) + c_t tau``, with
   ``tau = k - k_mid`` (:func:`frame_times`): two more nuisance parameters, the 2 x 2 time block
   eliminated by its Schur complement after the across block, so that the standard error of D
   is that of the whole fit. The accumulation also sums every product times tau and tau^2
   (``g_e^2, g_e g_p, g_p^2`` times tau and tau^2, ``g_e y, g_p y`` and the count times tau, with
   the first offset moments of three of them: 14 more block sums, formed from the running
   per-frame sums by summation by parts, one multiply-add per sum and frame), and the fit takes 14
   more moment images. Where the flow does not change the two terms cost precision (at 4 grey
   levels the informative fraction fell by 2.8 points (median) and up to 11.6 on bark and stone
   with the terms in every window; full calibration grid), so each window keeps them only where
   they pay by Akaike's rule, together with the across-flow test of step 5: the fit of least
   ``rss / (C s^2) + 2 p`` among the fits with and without the time slopes, with the affine and
   with the constant across-flow (p = 8, 6, 6, 4; s^2 the largest fit's; ties to the smaller
   model), its own s^2 for its standard error. Measured (1 grey level; the changing flow's terms
   without -> with): an exact approach to a plane at 0.45 m (the tests' Gaussian texture, 24
   frames, 8-bit), coverage at 3 stderr 0.764 -> 0.999 and at 2 stderr 0.624 -> 0.980, median
   relative error 3.0 -> 0.8 % (at 0.35 m 0.671 -> 0.991, 0.517 -> 0.932: D itself changes by a
   fifth over those frames); the rendered rig's forward run
   (calibration study, ``--rig``; bark) 0.944 -> 0.998 and 0.886 -> 0.989, median relative error
   2.0 -> 0.9 %, and at 4 grey levels false caution on the wall 2.7 -> 1.8 %; stone 0.857 ->
   0.992 and 0.769 -> 0.961, false caution 3.8 -> 0.8 % (at 4 grey levels 5.9 -> 4.2 %, still
   above the 2 % target). Full calibration grid (its motions' flow does not change): cells
   missing a target 2 -> 6 of 720, the 4 new ones on coverage at 3 stderr only, 0.9884-0.9894
   where they had met the target by 0.0002-0.0010 (0.5 and 1 grey levels: the two layers on
   brick and on the wall, next to the layers' outline, and the wall zooming at 0.005 / frame
   under the flicker, next to the border); the informative fraction at most 0.5 points lower
   anywhere. Cost: docs/detector.md, speed. With ``changing_flow=False`` the detector is the
   one before this step, bit for bit.
14. The halves' test (``halves_test``, default on). Step 13 lets the flow change linearly over
   the frames, but D itself is one number for the whole window, and on an approach it changes:
   ``D_k = r / (1 - tau r)`` grows by about ``r^2`` per frame, by a tenth over 20 central frames
   at ``r = 0.01``. The whole window's fit then gives a mean of the ``D_k`` weighted by where
   the texture's information lies in each frame, while the truth (and what the hazard levels
   mean) is their plain mean over the central frames. Where the texture moves across the window
   those weights differ strongly between the first and the second half of the sequence, and the
   error reaches several standard errors (the wall approached at 0.01 / frame, 0.5 grey levels,
   the noise given: coverage at 3 stderr 0.91; the plain mean of the two halves' own fits 0.98;
   their inverse-variance mean 0.92, as bad as the whole window: it is the weighting, not the
   halves' other terms). So the fine pass sums the two halves of the central frames apart
   (:func:`window_halves`; the whole window's sums are their sum, their times moved to the
   window's middle, so the accumulation costs the same), fits the whole window and each half
   alone, and compares them. If D does not change, the whole window's D, W, is the efficient
   estimate and the halves' mean ``A = (D_1 + D_2) / 2`` an unbiased one, so W - A has variance
   ``g^2 = se_A^2 - se_W^2`` (Hausman's test: the efficient estimate is uncorrelated with its
   difference from any other unbiased one), and its mean B is W's bias. With B^2 estimated by
   ``max((W - A)^2 - g^2, 0)``, the blend ``lam W + (1 - lam) A`` of least mean square error
   has ``lam = g^2 / (g^2 + B^2)`` and the error variance ``se_W^2 + (1 - lam)^2 g^2 + lam^2
   B^2``, the reported stderr (:func:`blend_halves`). Where the halves agree within their
   errors lam is near 1 and the whole window's precision stays; where they disagree the answer
   moves to the halves' mean and its stderr. No threshold is involved. Where a half has not
   enough data, and with fewer than ``2 MIN_HALF_FRAMES`` central frames, the whole window's
   fit alone. Measured: with D constant (translation and zoom at 1 to 4 grey levels, five
   cells) ``|W - A| / g`` stayed within 3 at 99.7-99.96 % of the pixels where both halves have
   data, within 2 at 97.5-99.7 % (a Gaussian: 99.7 and 95.4 %), as the test assumes; on the full
   calibration grid the cells missing a target went from 41 to 20 of 816 (the approach at 0.01 /
   frame at 0.5 grey levels from 0.907-0.936 within 3 stderr to 0.974-0.999), none new, the
   informative fraction at most 2.8 points lower in any cell (median 0.1), the median relative
   error within 0.8 points. Cost: the fine fit solves three windows instead of one, from two
   sets of window sums (the whole window's formed from the halves', in the same pass:
   :func:`divergence._fit.directional_fits` with ``halves``; docs/detector.md, speed). With
   ``halves_test=False`` the detector is the one before this step, bit for bit.
15. The accelerating flow's terms (``accelerating_flow``, default on; with ``changing_flow``).
   On an approach at speed V to a surface at depth Z(tau) = Z_mid - V tau, D(tau) = D_0 / (1 -
   D_0 tau) = D_0 (1 + D_0 tau + D_0^2 tau^2 + ..), and the flow at X from the window's centre p
   is D(tau) (p + X - x_c) (x_c the focus of expansion), so its projection is, to second order
   in tau, ``f = a + b . X + a_t tau + (b_t . X) tau + a_tt tau^2``: D itself has a time slope
   (``b_t = D_0 b``) and the flow at p bends (``a_tt = D_0 a_t``). Step 13 holds b constant over
   the frames, so its D is a mean of D(tau) weighted by where the texture carries information in
   each frame (the bias step 14 blends away), and the bend is read partly as a slope. So the fine
   fit may add b_tx, b_ty and a_tt, three more nuisance parameters (11 in all, with the affine
   across-flow and step 13's time slopes); D = b . e is then D at the window's middle whatever
   the weights, for a D that changes linearly. The accumulation sums ``g_e^2`` times tau^3 and
   tau^4, ``g_e g_p`` times tau^3, ``g_e y`` and the count times tau^2 (by summation by parts, as
   in step 13) and the offset moments these terms need: 15 more block sums (49 in all); the fit
   takes 21 more moment images (61) and solves the 11 x 11 normal equations by a Cholesky
   factor ``M = U^T U`` with the slope last, so that with ``z = U^-T r`` the residual is
   ``sum y^2 - |z|^2``, the slope ``U_22^-1 (z_9, z_10)`` and its block of ``M^-1`` is
   ``(U_22^T U_22)^-1`` (U_22 the trailing 2 x 2 of U); a pivot at most 1e-9 of its diagonal
   entry (a regressor nearly a combination of the others) leaves the window to step 13's fits.
   Akaike's rule decides, against step 13's largest fit (8 parameters), with the 11-parameter
   fit's s^2: it is the answer where ``rss_8 - rss_11 > 3 x 2 C s^2``; elsewhere the choice of
   step 13 stands. Measured (the terms without -> with, calibration study, 0.5 grey levels, the
   noise given; the terms are the expansion's, nothing was fitted; a numpy prototype on the
   same sums, always the largest fit, showed that both are needed: on the wall approached at
   0.01 / frame D's time slope alone 0.978 -> 0.978 with the halves' test and 0.911 -> 0.973
   without it, with the bend too 0.986 and 0.988): the wall
   approached at 0.01 / frame within 3 stderr 0.977 -> 0.984 (1 grey level 0.987 -> 0.994),
   the portrait 0.981 -> 0.986 (1 grey level 0.989 -> 0.993), brick 0.988 -> 0.993; the
   tests' exact approach to a plane at 0.35 m (1 grey level, without the halves' test) within 2
   stderr 0.932 -> 0.995. Full calibration grid (seed 0): cells missing a target 20 -> 10 of
   816, none new; the informative fraction at most 1.9 points lower in any cell (stone and the
   wall translating at 1.5 px / frame; median 0.06), coverage within 3 stderr at most 0.003
   lower. Where nothing accelerates Akaike's rule takes the terms by chance in about a tenth of
   the windows (``P(chi^2_3 > 6) = 0.11``), each time with the larger fit's stderr. Cost:
   docs/detector.md, speed. With ``accelerating_flow=False`` the detector is the one before this
   step, bit for bit.
16. The commutator's A from D (``commutator_from_divergence``, default on). Step 8's term
   ``sigma^2 A : Hess S`` needs the flow's gradient A at every sample, and needs it well: at a
   sharp straight edge the Hessian is large, so an error dA of A is an error
   ``sigma^2 dA : Hess S`` of the sample, tied to the edge and alike in every frame. Step 10
   takes A from the first fine pass's flow, the central differences of its offsets averaged over
   the fit's window. Those offsets carry texture-tied errors of a few hundredths of a pixel, and
   their differences put an error of about 2e-3 / frame into A (rms of A_xx and A_yy, the wall
   approached at 0.01 / frame, 0.5 grey levels: a fifth of A itself). The window's own estimate
   of A's symmetric part (all the commutator needs, the Hessian being symmetric) is D:
   ``D_phi = e_phi^T A e_phi = A_xx cos^2 + (A_xy + A_yx) cos sin + A_yy sin^2``. So a D pass
   (:func:`fine_commutator`) measures D_phi along the first fine pass's flow: that pass's frames
   and 4 x 4 blocks, the fine fit's model (the window-affine across-flow and the changing flow's
   terms) and step 10's commutator. Per block the three components are the least squares
   solution of those equations over the directions with enough data and a credible D, weighted by
   ``1 / stderr^2`` (:func:`symmetric_gradient`; credible: ``|D| <= 2 max_image_motion_px /
   window_px`` give or take 3 stderr, as a flow within the motion limit at both ends of a window
   cannot change by more across it, :func:`_credible_divergence`). They are averaged over the
   fit's window as step 10's are, each block weighted by the inverse of its variance (the
   solution's, from the same normal equations), and interpolated to the pixels; where fewer than
   half the window's blocks have them, step 10's A stays. The D pass needs the changing flow's
   terms: an approach's flow changes over the frames, and without them its D is far off (the
   study's wall approached at 0.01 / frame, within 3 stderr: 0.967 with such a D pass).
   Measured (calibration study, seed 0, 0.5 grey levels, the noise given; step 10's A -> this
   step's): rms error of (A_xx, A_xy + A_yx, A_yy) on the wall's approach (2.1, 1.5, 2.0)e-3 ->
   (0.47, 0.81, 0.49)e-3 / frame; within 3 stderr the wall approached at 0.01 / frame 0.984 ->
   0.999, the portrait 0.986 -> 0.998, the two layers on the wall 0.987 -> 0.999 and on brick
   0.984 -> 0.995 (the inverse-variance average keeps the blocks across the layers' outline,
   whose fits do not hold, from the far layer's A). With the exact A (``A = D I`` of the
   approach) the two approaches gave 0.999 and 0.9995: what the study had left there was A's
   error, not the fit's model of time. Full calibration grid: cells missing a target 10 -> 1 of
   816, none new (docs/detector.md, with the held-out seeds and the rig). Cost:
   docs/detector.md, speed. With ``commutator_from_divergence=False`` the detector is the one
   before this step, bit for bit.

Error model and the a-priori thresholds
---------------------------------------
Assumption: each frame carries independent Gaussian noise of ``noise_sigma_grey`` grey levels per
pixel (sigma_n); the scene is rigid and Lambertian over the sequence.

- Noise through the filters. With h the 2-D smoothing kernel, d the derivative-of-Gaussian kernel
  and c the temporal stencil, a gradient component of pure noise has standard deviation
  ``sigma_g = sigma_n ||d||_2`` and the temporal derivative ``sigma_t = sigma_n ||h||_2 ||c||_2``
  (``||c||_2^2 = 130 / 144`` for the 5-frame stencil, 1 / 2 for the 3-frame one).
- Gradient floor: ``g_min = gradient_floor_k * sigma_g``. Pure-noise gradient magnitudes are
  Rayleigh with scale sigma_g, so ``P(|g| > g_min) = exp(-k^2 / 2)`` (1.1 % for k = 3): below the
  floor the orientation, hence the bin, is noise. The floor applies to the gradient that
  selects (the selection by the neighbouring frames' gradient: the mean of two frames', noise
  ``sigma_g / sqrt(2)``), at ``k sigma_g / sqrt(2)``.
- Noise unknown (``noise_sigma_grey=None``): sigma_n is estimated from the frames by
  :mod:`divergence.noise` (a motion-compensated 4th temporal difference along the coarse shift,
  robust spread; -2.1 % to +1.7 % of the added noise on the procedural families in every cell of
  the calibration study, +12 % at worst on the portrait zooming at 0.015 / frame at 0.5 grey),
  an upper bound (the unshifted difference) serving the first coarse pass; the value is reported
  as ``noise_sigma_grey``. The coarse pass then runs again with the estimate: on the upper bound
  its gradient floor is too high, and its flow, which underestimates near the motion limit, let
  pixels beyond it through (the portrait zooming at 0.015 / frame at 0.5 grey: informative
  fraction 0.933 against 0.875 with the noise given, the extra pixels moving 2.0-2.5 px / frame,
  coverage at 3 stderr 0.984; with the coarse pass again 0.877 and 0.993). It costs one coarse
  pass, only when the noise is estimated.
- Residual variance: ``s^2 = max(RSS / (n - p), sigma_t^2)`` (p the parameters of the fit the
  window chose in the fine pass, 8, 6 or 4, steps 5 and 13; 4 in the coarse one). The residual
  carries what the noise model cannot know a priori (bin error ``|u - w| tan Delta`` times
  ``g . e``, linearisation error, rendering artefacts); the a-priori noise is a floor, so the
  detector never claims more precision than the noise allows.
- Correlation factor. Neighbouring samples share noise through h and texture through d, so the
  n samples of a window are not independent. For a sum ``sum_i (g_i . e) eps_i x_i`` with
  ``eps`` smoothed noise and ``g`` the gradient of a white texture, both filtered as above,
  ``var = sigma_t^2 E[(g.e)^2] C sum_i x_i x_i^T`` with ``C = sum_delta rho_d(delta) rho_h(delta)``,
  the overlap of the two normalised autocorrelations: computed from the kernels, about 4.2 for
  sigma = 1 px. Hence ``cov(a, b_x, b_y) = C s^2 M^-1``, ``M = sum w [1, x, y]^T [1, x, y]``, and
  ``stderr(D_phi)^2 = C s^2 e^T (M^-1)_slope e``. Accumulating over frames adds samples: M grows
  like the number of central frames and the standard error falls like its inverse square root.
  This treats the stencils of successive frames as independent. They share frames, and the
  shared noise cancels partly in the sum over frames (entirely for a static scene: the sum of
  central differences telescopes), so for the noise the model is an upper bound: measured on
  translating textures with added noise it is 1.4 to 2 times the observed spread
  (tests/test_detector.py). Errors tied to the texture (the linearisation of the residual motion,
  a divergence that changes during the sequence) do not average over frames when the texture
  moves slowly; they enter s^2 but are divided by the number of frames, so for them the
  standard error is optimistic: on the synthetic approach sequences the rms error was about 5
  times the reported standard error. The information test below relies on it only at the
  caution level, where both are small. The calibration study (``python -m
  divergence.calibration``) measures it on sequences with exact D: repeated noise seeds on one
  texture split the error into a part that changes with the noise (0.4 to 0.46 of the stderr:
  the noise model is conservative) and a part tied to the texture (rms 0.7 to 1.7 stderr, tails
  to 5-8 without the window-affine across-flow). With the window-affine across-flow and without
  the smoothing / motion commutator and the block offset moments (docs/detector.md,
  calibration), the texture-tied part on zooms grew with the divergence and with the smoothing
  scale (brick, zoom 0.005 / frame: rms z 1.18, 1.30, 1.76 at sigma 0.7, 1, 1.5 px; 0.02 /
  frame: 2.07, 2.48, 2.58), as the smoothing does not commute with a non-translational motion
  (``d/dk (h * I) = -u . grad S - sigma^2 A : Hess S`` for an affine flow with gradient A), and
  with the 2 x 2 pooling (pool 1: 1.30 -> 1.02). Both are modelled: the commutator (step 8, with
  the camera pixel's blur, step 11) and the block offset moments (step 4). Not modelled: the
  linearisation about the integer shift, blur beyond its second moment (for the Gaussian the
  commutator is exact for an affine flow; the pixel's box adds a term about ``k^2 / 40`` of its
  own, which is 1 / 12 of sigma^2), a flow whose change over the frames is not linear (step 13
  models the linear part; a divergence that changes is tested for by step 14, which falls back
  on the halves of the sequence, within which it changes half as much), and a commutator's A
  across a motion boundary (docs/detector.md, calibration).
- Data sufficiency: a window and direction is information only with at least
  ``n_min = min_independent_samples * C`` samples (``min_independent_samples`` independent ones),
  and only if the window is not one-sided: the centroid of the part of the window where samples
  can exist (away from the border, shifted samples inside the frame) lies within a quarter window
  of the pixel. The estimate must interpolate its data, not extrapolate it: at the image border
  the extrapolation gave significant false D on rendered tilts (1.4 % danger, against 0.1 %
  with the one-sided windows refused).
- Detectable divergence: a full window of L^2 pixels with fraction p = 2 delta / pi of them in the
  bin, all at the gradient floor, over n_c central frames has
  ``sum w s^2 = g_min^2 p n_c L^2 (L^2 - 1) / 12`` along the slope, so
  ``D_min = significance * sqrt(C sigma_t^2 / (g_min^2 p n_c L^2 (L^2 - 1) / 12))``; stronger
  texture lowers it in proportion to ``g_min / |g|``.
- Bin bias bound: were c not estimated, a sample error of at most ``beta = r tan(delta)`` (r the
  across-flow left after the shift, at most ``residual_motion``) that changes sign across the
  window would move the slope by up to ``3 beta / L`` (``sum |s| / sum s^2`` of a uniform window).
  Estimating c removes its constant part; what is left is the variation of c over the window.
  Reported, not used to label.
- Hazard levels (docs/design.md §4 step 6, shared with the ground truth):
  ``D_danger = v / d_danger`` and ``D_caution = v / d_caution`` (1 / frame) from
  :class:`HazardLevels` and the known forward speed v.
- Information: a direction is informative at a pixel when it has enough data and its value is
  decided at the caution level: either significantly nonzero, ``|D| >= z stderr``, or confidently
  below caution, ``|D| + z stderr < D_caution`` (z = ``significance``). In between the value is
  noise, and NO_INFORMATION wins over a guess.

Every threshold is returned, with its unit, in ``Detection.thresholds``.

Limits
------
Image motion is measured globally on a quarter-resolution copy of three frame triplets (start,
middle, end; the median counts),
``|u|_rms ~ sqrt(2 sum S_t^2 / sum |g|^2)`` (isotropic texture: ``E[(g . u)^2] = |u|^2 E|g|^2 / 2``;
3-frame differences there, where motion is a quarter); above ``max_image_motion_px`` the detector
raises ``ValueError``. Locally, pixels whose coarse flow exceeds the limit are NO_INFORMATION.
The limit is what the coarsest pass linearises well (at most 1 px there): 2 px / frame with the
default single coarse level, ``2^coarse_levels`` px / frame with more (``coarse_levels=2`` and
``max_image_motion_px=4``: a 3.5 px / frame translation gave rms D 2e-4 / frame). Samples within
the filters' support of the border, and one-sided windows, are NO_INFORMATION. Perspective pan and
tilt leave a true residual ``D_phi`` of about ``2 |omega| r / f`` (docs/design.md §3), which the
detector measures, as it should.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np

from divergence import _accumulation, _filters, _fit, _masks, _resample, noise, photometric
from divergence.detection import Detection
from divergence.hazard import HazardLevels, label_hazard

__all__ = ["Detection", "DetectorParams", "detect"]

_DEFAULT_LEVELS = HazardLevels()
# Per-pixel noise std after one cv2.pyrDown: the 5-tap binomial [1 4 6 4 1] / 16 in 2-D has
# sum k^2 = (70 / 256)^2, so the std shrinks by 70 / 256 (neighbours stay slightly correlated).
_PYRDOWN_NOISE_GAIN = 70.0 / 256.0
# Photometric normalisation passes: each measures what the last left. The coarse flow absorbs
# part of a brightness change (measured: about 16 %), so the gain left falls by about 6 times
# per pass: 1 %/frame -> 0.16 -> 0.025 %/frame after three.
_PHOTOMETRIC_ITERATIONS = 3
_COMMUTATOR = True
_COARSE_AGAIN = True
# The first fine pass (the flow from a first fine pass) uses every other central frame.
_FINE_FLOW_STEP = 2
# Photometric normalisation passes along that flow, after the coarse ones.
_PHOTOMETRIC_FINE_ITERATIONS = 2


@dataclass(frozen=True)
class DetectorParams:
    """Detector tunables. Defaults: the paper's setting where it gives one (4 directions)."""

    n_directions: int = 4  # [-] principal directions phi = j pi / n over [0, pi)
    bin_tolerance_deg: float = 22.5  # [deg] max angle between gradient and e_phi (22.5: bins tile)
    smoothing_sigma_px: float = 1.0  # [px] Gaussian pre-smoothing of every frame
    # [px^2] second moment per axis of the camera's pixel response, the blur the frames come
    # with (a pixel integrating over its area: a 1 px box, 1 / 12; 0 for point sampling)
    pixel_blur_px2: float = 1.0 / 12.0
    window_px: int = 21  # [px] side of the square least-squares window (odd)
    # [grey level] per-pixel image noise std the error model assumes; None: estimated from the
    # frames (divergence.noise, reported in Detection.thresholds)
    noise_sigma_grey: float | None = 1.0
    gradient_floor_k: float = 3.0  # [noise gradient std] gradient floor g_min = k sigma_g
    significance: float = 3.0  # [standard errors] z of the information test
    min_independent_samples: float = 30.0  # [-] independent samples per window and direction
    max_image_motion_px: float = 2.0  # [px / frame] image motion handled (coarse-to-fine)
    coarse_to_fine: bool = True  # [-] shift by a coarse flow before the fine pass
    coarse_levels: int = 1  # [-] pyrDown levels of coarse flow; handles about 2^levels px / frame
    pyramid_level: int = 0  # [-] pyrDown steps before measuring (0: full resolution)
    # [-] divide out a measured brightness gain per frame, affine over the image
    # (divergence.photometric: exposure changes, flicker, drifting light)
    photometric_normalisation: bool = False
    # [-] with 8-bit frames, drop the samples whose stencil lies within the filters' radius of a
    # pixel at 0 or 255 (the sensor clipped there: brightness constancy does not hold); at
    # pyramid_level 0 only
    drop_clipped: bool = True
    # [-] the fine fit keeps the window-affine across-flow only where its two terms lower the
    # residual by more than Akaike's penalty (module docstring, step 5); else the constant one
    across_flow_test: bool = True
    # [-] the fine fit lets the projected flow and the across-flow change linearly over the
    # frames (two more nuisance parameters: an approach's flow grows; module docstring, step 13)
    changing_flow: bool = True
    # [-] the fine pass also fits each half of the frames and blends the halves' mean into the
    # whole window's D where they disagree beyond their errors (D that changes during the
    # sequence; module docstring, step 14)
    halves_test: bool = True
    # [-] with changing_flow, the fine fit may also let the projected flow bend in time and D
    # change linearly over the frames (three more nuisance parameters: an approach accelerates;
    # module docstring, step 15), where Akaike's rule says they pay
    accelerating_flow: bool = True
    # [-] the fine pass's smoothing / motion commutator takes the flow's gradient A from D
    # measured in a pass of its own instead of the first fine pass's flow's differences (module
    # docstring, step 16)
    commutator_from_divergence: bool = True

    def __post_init__(self) -> None:
        for name in (
            "changing_flow",
            "halves_test",
            "accelerating_flow",
            "commutator_from_divergence",
        ):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.drop_clipped, bool | np.bool_):
            raise ValueError(f"drop_clipped must be True or False, got {self.drop_clipped!r}")
        if not isinstance(self.across_flow_test, bool | np.bool_):
            raise ValueError(
                f"across_flow_test must be True or False, got {self.across_flow_test!r}"
            )
        if not isinstance(self.n_directions, int | np.integer) or self.n_directions < 2:
            raise ValueError(f"n_directions must be an integer >= 2, got {self.n_directions!r}")
        if self.noise_sigma_grey is not None and (
            not np.isfinite(self.noise_sigma_grey) or self.noise_sigma_grey <= 0
        ):
            raise ValueError(
                f"noise_sigma_grey must be positive and finite, or None (estimated from the "
                f"frames), got {self.noise_sigma_grey!r}"
            )
        positive = (
            "bin_tolerance_deg",
            "smoothing_sigma_px",
            "gradient_floor_k",
            "significance",
            "min_independent_samples",
            "max_image_motion_px",
        )
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not np.isfinite(self.pixel_blur_px2) or not 0.0 <= self.pixel_blur_px2 <= 1.0:
            raise ValueError(
                f"pixel_blur_px2 must be between 0 and 1 px^2 (a pixel's own blur), got "
                f"{self.pixel_blur_px2!r}"
            )
        if self.bin_tolerance_deg >= 45.0:
            raise ValueError(
                f"bin_tolerance_deg must be below 45 deg (tan must stay small), got "
                f"{self.bin_tolerance_deg!r}"
            )
        if (
            not isinstance(self.window_px, int | np.integer)
            or self.window_px < 5
            or self.window_px % 2 == 0
        ):
            raise ValueError(f"window_px must be an odd integer >= 5, got {self.window_px!r}")
        if not isinstance(self.coarse_levels, int | np.integer) or not 1 <= self.coarse_levels <= 3:
            raise ValueError(f"coarse_levels must be 1, 2 or 3, got {self.coarse_levels!r}")
        if self.coarse_to_fine and self.max_image_motion_px > 2.0**self.coarse_levels:
            raise ValueError(
                f"max_image_motion_px must be at most 2^coarse_levels = {2**self.coarse_levels} "
                f"px / frame (each coarse level halves the motion to linearise), got "
                f"{self.max_image_motion_px!r}"
            )
        if not isinstance(self.pyramid_level, int | np.integer) or not 0 <= self.pyramid_level <= 2:
            raise ValueError(f"pyramid_level must be 0, 1 or 2, got {self.pyramid_level!r}")
        if self.smoothing_sigma_px > 5.0:
            raise ValueError(
                f"smoothing_sigma_px must be at most 5 px, got {self.smoothing_sigma_px!r}"
            )

    @property
    def phis(self) -> np.ndarray:
        """Principal directions ``(n_directions,)`` in radians, ``j pi / n``."""
        return np.arange(self.n_directions) * (np.pi / self.n_directions)


# ----------------------------------------------------------------------------- validation


def _frames_array(frames: object) -> np.ndarray:
    """The frames as one ``(N, H, W)`` array of their own dtype (a sequence stacked), checked
    for shape and dtype; ValueError saying why not."""
    if isinstance(frames, np.ndarray):
        arr = frames
    else:
        try:
            items = list(frames)  # type: ignore[call-overload]
        except TypeError:
            raise ValueError(
                f"frames must be an (N, H, W) array or a sequence of (H, W) arrays, got "
                f"{type(frames).__name__}"
            ) from None
        items = [np.asarray(f) for f in items]
        if not items:
            raise ValueError("frames must hold at least 3 frames, got 0")
        shapes = {f.shape for f in items}
        if len(shapes) != 1:
            raise ValueError(f"all frames must have the same shape, got shapes {sorted(shapes)}")
        dtypes = {f.dtype for f in items}
        if len(dtypes) != 1:
            raise ValueError(
                f"all frames must have the same dtype, got {sorted(str(d) for d in dtypes)}"
            )
        arr = np.stack(items)
    if arr.ndim != 3:
        raise ValueError(f"frames must have shape (N, H, W) (grey), got shape {arr.shape}")
    if arr.shape[0] < 3:
        raise ValueError(
            f"frames must hold at least 3 frames (central differences), got {arr.shape[0]}"
        )
    if arr.dtype != np.uint8 and not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"frames must be uint8 or floating point, got dtype {arr.dtype}")
    return arr


def check_frames(frames: object) -> np.ndarray:
    """Return frames as a float32 ``(N, H, W)`` array or raise ValueError saying why not."""
    arr = _frames_array(frames)
    with np.errstate(over="ignore"):  # beyond float32's range: infinite, refused just below
        stack = np.ascontiguousarray(arr, dtype=np.float32)
    # Checked after the conversion: a value beyond float32's range is infinite for the detector.
    if arr.dtype != np.uint8 and not _masks.all_finite(stack):
        raise ValueError("frames must be finite, got NaN or infinite pixels (or beyond float32)")
    return stack


def clipped_mask(raw: np.ndarray, sigma_px: float) -> np.ndarray | None:
    """``(H, N, W)`` uint8 (rows-first), 1 within the filters' radius ``ceil(3 sigma_px)`` of a
    pixel the sensor clipped (0 or 255 in 8-bit frames ``raw`` ``(N, H, W)``), or None: float
    frames (no known range) or nothing clipped."""
    if raw.dtype != np.uint8:
        return None
    mask = ((raw == 0) | (raw == 255)).astype(np.uint8)
    if not mask.any():
        return None
    radius = max(1, int(np.ceil(3.0 * sigma_px)))
    box = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return np.ascontiguousarray(np.stack([cv2.dilate(m, box) for m in mask], axis=1))


def check_intrinsics(intrinsics: object, height: int, width: int) -> np.ndarray:
    """Return the 3 x 3 K (float64) after checking it is a camera matrix for an H x W frame.

    Checked: shape, finiteness, fx, fy > 0, ``width`` / ``height`` attributes if the object has
    them, and a principal point in the central half of the frame.
    """
    k_matrix = getattr(intrinsics, "K", intrinsics)
    k_matrix = np.asarray(k_matrix, dtype=np.float64)
    if k_matrix.shape != (3, 3) or not np.isfinite(k_matrix).all():
        raise ValueError(f"intrinsics must be a finite 3 x 3 K, got shape {k_matrix.shape}")
    fx, fy, cx, cy = k_matrix[0, 0], k_matrix[1, 1], k_matrix[0, 2], k_matrix[1, 2]
    if fx <= 0 or fy <= 0:
        raise ValueError(f"intrinsics must have fx, fy > 0, got fx={fx}, fy={fy}")
    for attr, size in (("width", width), ("height", height)):
        declared = getattr(intrinsics, attr, None)
        if declared is not None and int(declared) != size:
            raise ValueError(
                f"intrinsics are for {attr} {declared} px but the frames have {attr} {size} px"
            )
    # A real principal point lies near the image centre; one for another image size does not.
    if abs(cx - (width - 1) / 2.0) > width / 4.0 or abs(cy - (height - 1) / 2.0) > height / 4.0:
        raise ValueError(
            f"intrinsics do not match the frame size: principal point ({cx}, {cy}) is not in the "
            f"central half of a {width} x {height} frame (centre ({(width - 1) / 2}, "
            f"{(height - 1) / 2}))"
        )
    return k_matrix


# ----------------------------------------------------------------------------- error model


@dataclass(frozen=True)
class _ErrorModel:
    sigma_grad: float  # [grey / px] noise std of one gradient component
    sigma_t: float  # [grey / frame] noise std of the temporal derivative
    gradient_floor: float  # [grey / px]
    correlation: float  # [-] C
    min_samples: float  # [pixel-frames]


@functools.lru_cache(maxsize=64)
def error_model(params: DetectorParams, n_frames: int) -> _ErrorModel:
    """The a-priori quantities of the module docstring, computed from the filter kernels
    (cached: the result is immutable and depends on the parameters and frame count only)."""
    if params.noise_sigma_grey is None:
        raise ValueError("the error model needs a noise std: estimate it first (divergence.noise)")
    h = _filters.smoothing_kernel_2d(params.smoothing_sigma_px)
    d = _filters.gradient_kernel_2d(params.smoothing_sigma_px)
    stencil = STENCILS[temporal_stencil(n_frames)]
    sigma_grad = params.noise_sigma_grey * float(np.sqrt((d**2).sum()))
    sigma_t = params.noise_sigma_grey * float(np.sqrt((h**2).sum() * (stencil**2).sum()))
    rho_h = _filters.autocorrelation(h)
    rho_d = _filters.autocorrelation(d)
    # Overlap of the two autocorrelations, aligned on their centres.
    ph = (rho_d.shape[0] - rho_h.shape[0]) // 2
    correlation = float((rho_d[ph : ph + rho_h.shape[0], ph : ph + rho_h.shape[1]] * rho_h).sum())
    return _ErrorModel(
        sigma_grad=sigma_grad,
        sigma_t=sigma_t,
        gradient_floor=params.gradient_floor_k * sigma_grad,
        correlation=correlation,
        min_samples=params.min_independent_samples * correlation,
    )


def derived_thresholds(
    params: DetectorParams,
    *,
    speed_m_per_frame: float,
    levels: HazardLevels,
    n_frames: int,
) -> dict[str, tuple[float, str]]:
    """Every threshold of the module docstring, as name -> (value, unit)."""
    model = error_model(params, n_frames)
    d_danger, d_caution = levels.thresholds_per_frame(speed_m_per_frame)
    tau_danger, tau_caution = levels.tau_frames(speed_m_per_frame)
    delta = np.deg2rad(params.bin_tolerance_deg)
    bin_fraction = min(1.0, 2.0 * delta * params.n_directions / np.pi) / params.n_directions
    side = params.window_px
    central = len(central_frames(n_frames))
    slope_info = model.gradient_floor**2 * bin_fraction * central * side**2 * (side**2 - 1) / 12.0
    d_min = params.significance * np.sqrt(model.correlation * model.sigma_t**2 / slope_info)
    bin_bias = residual_motion_px(params) * np.tan(delta)
    return {
        "noise_sigma_grey": (params.noise_sigma_grey, "grey level"),
        "noise_gradient_sigma": (model.sigma_grad, "grey level / px"),
        "noise_temporal_sigma": (model.sigma_t, "grey level / frame"),
        "gradient_floor": (model.gradient_floor, "grey level / px"),
        "correlation_factor": (model.correlation, "1"),
        "min_samples_per_window": (model.min_samples, "pixel-frames"),
        "bin_fraction": (bin_fraction, "1"),
        "min_detectable_divergence": (float(d_min), "1 / frame"),
        "residual_motion": (residual_motion_px(params), "px / frame"),
        "bin_bias_flow": (float(bin_bias), "px / frame"),
        "bin_bias_divergence_bound": (float(3.0 * bin_bias / side), "1 / frame"),
        "significance": (params.significance, "standard errors"),
        "tau_danger": (tau_danger, "frames"),
        "tau_caution": (tau_caution, "frames"),
        "divergence_danger": (d_danger, "1 / frame"),
        "divergence_caution": (d_caution, "1 / frame"),
        "max_image_motion": (params.max_image_motion_px, "px / frame"),
        "halves_test": (
            float(len(fine_runs(n_frames, params)) == 2),
            "1 if the whole window's D was tested against its halves'",
        ),
    }


def residual_motion_px(params: DetectorParams) -> float:
    """Motion left to the fine pass at the motion limit (px / frame).

    Without coarse-to-fine it is the limit itself. With it, half a pixel of rounding plus the
    half-resolution pass's own linearisation error, ``(k u / 2)^4 / 30`` relative at the typical
    wavenumber ``k = 1 / sigma`` of a texture smoothed at sigma.
    """
    u_max = params.max_image_motion_px
    if not params.coarse_to_fine:
        return u_max
    return 0.5 + u_max * (u_max / 2.0 / params.smoothing_sigma_px) ** 4 / 30.0


def _border_margin(params: DetectorParams) -> int:
    """Pixels at the border whose smoothed gradient sees the reflected border.

    The derivative-of-Gaussian's radius ``ceil(3 sigma)`` and one pixel more.
    """
    return int(np.ceil(3.0 * params.smoothing_sigma_px)) + 1


# Temporal derivative stencils over frames k-2..k+2 (or k-1..k+1), in 1 / frame.
STENCILS = {
    5: np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0,
    3: np.array([-1.0, 0.0, 1.0]) / 2.0,
}


def temporal_stencil(n_frames: int) -> int:
    """Frames in the temporal derivative: 5 when there are at least 5 frames, else 3."""
    return 5 if n_frames >= 5 else 3


def central_frames(n_frames: int) -> range:
    """Indices of the frames k at which the detector measures (and the ground truth must be
    accumulated): k = 2 .. N-3 with the 5-frame stencil, k = 1 .. N-2 with the 3-frame one."""
    half = temporal_stencil(n_frames) // 2
    return range(half, n_frames - half)


# The fewest central frames a half of the window may have for the halves' test (step 14): a
# half's fit may give the flow a time slope (step 13), which three frames determine with one
# frame to spare.
MIN_HALF_FRAMES = 3


def window_halves(n_frames: int) -> tuple[range, range] | None:
    """The central frames (:func:`central_frames`) in two consecutive halves, the first the
    shorter when their number is odd, or None when a half would have fewer than
    :data:`MIN_HALF_FRAMES` (step 14 of the module docstring)."""
    central = central_frames(n_frames)
    first = len(central) // 2
    if first < MIN_HALF_FRAMES:
        return None
    middle = central.start + first
    return range(central.start, middle), range(middle, central.stop)


def fine_runs(n_frames: int, params: DetectorParams) -> tuple[range, ...]:
    """The runs of central frames whose block sums the fine pass accumulates apart: the two
    :func:`window_halves` with ``params.halves_test`` (where there are halves), else all the
    central frames in one."""
    halves = window_halves(n_frames) if params.halves_test else None
    return (central_frames(n_frames),) if halves is None else halves


def run_middle(run: range) -> float:
    """The middle of a run of frames, the origin of its samples' times (:func:`frame_times`)."""
    return 0.5 * (run[0] + run[-1])


def time_moves(runs: tuple[range, range]) -> tuple[float, float]:
    """How far each of two runs' samples' times move (frames) to be measured from the middle of
    both (``tau' = tau - d``, d the middle of both less the run's own middle)."""
    middle = 0.5 * (runs[0][0] + runs[-1][-1])
    return middle - run_middle(runs[0]), middle - run_middle(runs[1])


def blend_halves(
    whole: dict[str, np.ndarray], first: dict[str, np.ndarray], second: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """D and its stderr from the whole window's fit and its two halves' (step 14 of the module
    docstring): ``W`` the whole window's D, ``A = (D_1 + D_2) / 2`` the halves' mean,
    ``g^2 = se_A^2 - se_W^2`` (floored at 0), ``B^2 = max((W - A)^2 - g^2, 0)``,
    ``lam = g^2 / (g^2 + B^2)`` (1 where both are 0), and D = ``lam W + (1 - lam) A`` with the
    stderr ``sqrt(se_W^2 + (1 - lam)^2 g^2 + lam^2 B^2)``; the whole window's fit alone where a
    half has not enough data. The arrays ``d``, ``d_se``, ``enough`` are on one grid; the
    result has those three, ``enough`` the whole window's."""
    w, w_se, enough = whole["d"], whole["d_se"], whole["enough"]
    both = enough & first["enough"] & second["enough"]
    with np.errstate(invalid="ignore"):
        mean = np.where(both, 0.5 * (first["d"] + second["d"]), w)
        mean_var = np.where(both, 0.25 * (first["d_se"] ** 2 + second["d_se"] ** 2), w_se**2)
        g2 = np.maximum(mean_var - w_se**2, 0.0)
        b2 = np.maximum((w - mean) ** 2 - g2, 0.0)
        total = g2 + b2
        lam = np.where(total > 0.0, g2 / np.where(total > 0.0, total, 1.0), 1.0)
        d = lam * w + (1.0 - lam) * mean
        var = w_se**2 + (1.0 - lam) ** 2 * g2 + lam**2 * b2
    return {
        "d": np.where(both, d, w),
        "d_se": np.where(both, np.sqrt(var), w_se),
        "enough": enough,
    }


def fine_estimate(
    parts: list[np.ndarray],
    runs: tuple[range, ...],
    region: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    pool: int,
) -> dict[str, np.ndarray]:
    """The fine pass's D, stderr and ``enough`` at the pixels from the block sums of its
    :func:`fine_runs` (``parts``, in order): the whole window's fit, and with two halves the
    blend of :func:`blend_halves` (step 14)."""
    height, width = region.shape

    def fit(blocks: np.ndarray, **kwargs) -> dict[str, np.ndarray]:
        return _fit_directions(
            blocks, region, params, model, params.window_px, pool=pool, outputs=("d", "d_se"),
            upsample=False, **kwargs,
        )  # fmt: skip

    if len(parts) == 1:
        whole = fit(parts[0])
    else:
        # The whole window (both halves' sums as one, their times moved to the window's middle:
        # divergence._fit.combine_runs) and each half, in one pass of the fit.
        whole = blend_halves(*fit(parts[0], other=parts[1], moves=time_moves(runs)))
    return _to_pixels(whole, ("d", "d_se"), pool, height, width)


def _accumulate(
    raw: np.ndarray,
    params: DetectorParams,
    gradient_floor: float,
    shift: np.ndarray | None,
    flow: np.ndarray | None,
    margin: int,
    frame_step: int = 1,
    pool: int = 2,
    noise_gradient_sigma: float = 0.0,
    commutator: bool | np.ndarray = False,
    filtered: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    clipped: np.ndarray | None = None,
    times: bool = False,
    runs: tuple[range, ...] | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Per-direction sums over the central frames and ``pool x pool`` blocks of the data.

    ``raw``: ``(N, H, W)`` float32 frames (smoothed here, with their gradients at every
    ``frame_step``-th central frame, by :func:`divergence._filters.smooth_and_gradients`).
    ``filtered``: ``raw`` already filtered by :func:`_filter_all` (rows-first smoothed frames and
    the gradients of every frame from the first central frame - 1 to the last + 1), or None.
    ``shift``: ``(2, H, W)`` integer px / frame by which frame k+m is sampled at ``x + m shift``
    (exact, no interpolation), and ``flow`` the smooth flow it was rounded from, or both None.
    Returns the block sums, a list with one per run (``runs`` below), each
    ``(ceil(H / pool), n_phi, N_BLOCK_SUMS, ceil(W / pool))`` float64 of
    :data:`divergence._accumulation.BLOCK_SUMS` (``g_e^2, g_e y, y^2, n, g_e g_p, g_p^2, g_p y``
    and their offset moments, with ``y = g_e (e . s) + g_p (e_perp . (s - w)) - S_t``, module
    docstring step 3) and the sampling region ``(H, W)`` uint8 (1 where samples can exist: away
    from the border, shifted samples inside the frame). ``clipped``: ``(H, N, W)`` uint8, 1 near a
    clipped pixel (:func:`clipped_mask`), or None. ``times``: also the sums weighted by the
    samples' times ``tau = k - k_mid`` (k_mid the middle of the frames used) and ``tau^2``
    (:data:`divergence._accumulation.ALL_SUMS`, for the changing flow's terms, step 13).
    ``runs``: runs of consecutive central frames, each summed apart (the halves of the window,
    step 14; each with its times from its own middle), or None: all the central frames in one.
    The region, the commutator terms and (with several runs) the filtered frames are made once
    for all the runs. ``commutator``: True for the terms of :func:`_commutator_terms` of
    ``flow``, or the ``(3, H, W)`` terms themselves (:func:`fine_commutator`).
    """
    n_frames, height, width = raw.shape
    half = temporal_stencil(n_frames) // 2
    if shift is None:
        shift = np.zeros((2, height, width), dtype=np.int32)
        flow = np.zeros((2, height, width), dtype=np.float32)
    # The shifted samples must be as far from the border as the unshifted ones.
    region = _masks.sampling_region(shift, margin, half)
    central = central_frames(n_frames)
    runs = (central,) if runs is None else tuple(runs)
    for run in runs:
        if run.step != 1 or len(run) == 0 or run.start < central.start or run.stop > central.stop:
            raise ValueError(f"runs must be consecutive central frames of {central}, got {run}")
    if filtered is None and len(runs) > 1:
        filtered = _filter_all(raw, params)
    if isinstance(commutator, np.ndarray):
        if commutator.shape != (3, height, width):
            raise ValueError(
                f"commutator terms must be (3, {height}, {width}), got {commutator.shape}"
            )
        terms = commutator
    else:
        terms = (
            _commutator_terms(flow, commutator_sigma_px(params), params.window_px)
            if commutator
            else None
        )
    parts = []
    for run in runs:
        frames = np.array(run[::frame_step], dtype=np.int64)
        gradient_frames, own, select, after = selection_frames(frames)
        if filtered is None:
            smoothed, gx, gy = _filters.smooth_and_gradients(
                raw, params.smoothing_sigma_px, gradient_frames, rows_first=True
            )
        else:
            # Every frame's gradient from the first central frame - 1 on: the indices of
            # selection_frames (relative to frames[0] - 1) hold for a run from the first central
            # frame, and move by the lag for a later one.
            smoothed, gx, gy = filtered
            lag = run.start - central.start
            own = own + lag
            select, after = (np.where(i >= 0, i + lag, i) for i in (select, after))
        parts.append(
            _accumulate_filtered(
                smoothed,
                gx,
                gy,
                frames,
                half,
                shift,
                flow,
                region,
                params,
                gradient_floor,
                pool,
                noise_gradient_sigma=noise_gradient_sigma,
                commutator=terms,
                gradient_index=own,
                select_index=select,
                select_next=after,
                clipped=clipped,
                tau=frame_times(frames) if times else None,
            )
        )
    return parts, region


def frame_times(frames: np.ndarray) -> np.ndarray:
    """The samples' times ``tau = k - k_mid`` (frames) of the central frames ``frames``, k_mid
    their middle: the time-slope terms' origin (step 13 of the module docstring)."""
    frames = np.asarray(frames, dtype=np.float64)
    return frames - 0.5 * (frames[0] + frames[-1])


def _filter_all(raw: np.ndarray, params: DetectorParams):
    """The smoothed frames and the gradients every :func:`_accumulate` of ``raw`` needs, whatever
    its ``frame_step`` (rows-first, as :func:`divergence._filters.smooth_and_gradients`)."""
    frames = np.array(central_frames(raw.shape[0]), dtype=np.int64)
    gradient_frames = selection_frames(frames)[0]
    return _filters.smooth_and_gradients(
        raw, params.smoothing_sigma_px, gradient_frames, rows_first=True
    )


_SELECT_PREVIOUS = True
_SELECT_PAIR = True


def selection_frames(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The frames whose gradients the accumulation needs, for the central frames ``frames``:
    ``(gradient_frames, own, select, after)``, ``gradient_frames`` every frame from
    ``frames[0] - 1`` to ``frames[-1] + 1``, ``own[f]`` the index there of frame ``frames[f]``,
    ``select[f]`` that of frame ``frames[f] - 1`` and ``after[f]`` that of frame
    ``frames[f] + 1``, whose mean gradient (at ``x - shift`` and ``x + shift``) selects and bins
    the sample (the selection by the neighbouring frames' gradient, step 9 of the module
    docstring)."""
    frames = np.asarray(frames, dtype=np.int64)
    none = np.full(len(frames), -1)
    if not _SELECT_PREVIOUS:
        return frames, np.arange(len(frames)), none, none
    first = int(frames[0]) - 1
    last = int(frames[-1]) + (1 if _SELECT_PAIR else 0)
    gradient_frames = np.arange(first, last + 1, dtype=np.int64)
    after = frames + 1 - first if _SELECT_PAIR else none
    return gradient_frames, frames - first, frames - 1 - first, after


def _accumulate_filtered(
    smoothed: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    frames: np.ndarray,
    half: int,
    shift: np.ndarray,
    flow: np.ndarray,
    region: np.ndarray,
    params: DetectorParams,
    gradient_floor: float,
    pool: int,
    *,
    noise_gradient_sigma: float = 0.0,
    commutator: np.ndarray | None = None,
    gradient_index: np.ndarray | None = None,
    select_index: np.ndarray | None = None,
    select_next: np.ndarray | None = None,
    clipped: np.ndarray | None = None,
    tau: np.ndarray | None = None,
    out: np.ndarray | None = None,
    subtract: bool = False,
) -> np.ndarray:
    """:func:`_accumulate`'s sums from frames already filtered (rows-first ``(H, N, W)`` smoothed,
    ``(H, F, W)`` gradients at the central frames ``frames``): the per-frame step that
    :mod:`divergence.stream` also calls, one frame at a time, for its running sums.
    ``commutator``: the ``(3, H, W)`` terms of :func:`_commutator_terms`, or None. ``tau``: the
    samples' times per frame (the sums weighted by them too), or None. ``out``, ``subtract``:
    running sums to add the sums to, or subtract them from, in place
    (:func:`divergence._accumulation.accumulate_blocks`)."""
    # The floor applies to the gradient that selects: the mean of two frames' has noise
    # sigma_g / sqrt(2), and the floor is k times the selecting gradient's noise.
    if select_next is not None and np.any(np.asarray(select_next) >= 0):
        gradient_floor = gradient_floor * float(np.sqrt(0.5))
    return _accumulation.accumulate_blocks(
        smoothed,
        gx,
        gy,
        frames,
        half,
        shift,
        flow,
        region,
        params.phis,
        gradient_floor,
        float(np.deg2rad(params.bin_tolerance_deg)),
        pool,
        rows_first=True,
        noise_gradient_sigma=noise_gradient_sigma,
        commutator=commutator,
        gradient_index=gradient_index,
        select_index=select_index,
        select_next=select_next,
        clipped=clipped,
        tau=tau,
        out=out,
        subtract=subtract,
    )


def commutator_sigma_px(params: DetectorParams) -> float:
    """The blur whose commutator with the motion the fine pass takes out (the smoothing /
    motion commutator, step 8 of the module docstring): the smoothing's and the camera pixel's
    together, ``sqrt(sigma^2 + pixel_blur_px2)`` (px)."""
    return float(np.sqrt(params.smoothing_sigma_px**2 + params.pixel_blur_px2))


def _commutator_terms(flow: np.ndarray, sigma_px: float, window_px: int = 1) -> np.ndarray:
    """``sigma^2 (A_xx, A_xy + A_yx, A_yy)`` ``(3, H, W)`` float32 of the flow ``(2, H, W)``: its
    gradient A by central differences, one-sided at the border, averaged over a ``window_px``
    square (the fit's window: the gradient of the window's affine flow; the smoothing / motion
    commutator, step 8 of the module docstring)."""
    u = np.asarray(flow[0], dtype=np.float32)
    v = np.asarray(flow[1], dtype=np.float32)
    s2 = np.float32(float(sigma_px) ** 2)
    out = np.empty((3, *u.shape), dtype=np.float32)

    def d_dx(a: np.ndarray) -> np.ndarray:
        d = np.empty_like(a)
        d[:, 1:-1] = (a[:, 2:] - a[:, :-2]) * np.float32(0.5)
        d[:, 0] = a[:, 1] - a[:, 0]
        d[:, -1] = a[:, -1] - a[:, -2]
        return d

    def d_dy(a: np.ndarray) -> np.ndarray:
        d = np.empty_like(a)
        d[1:-1] = (a[2:] - a[:-2]) * np.float32(0.5)
        d[0] = a[1] - a[0]
        d[-1] = a[-1] - a[-2]
        return d

    np.multiply(d_dx(u), s2, out=out[0])
    np.multiply(d_dy(u) + d_dx(v), s2, out=out[1])
    np.multiply(d_dy(v), s2, out=out[2])
    if window_px > 1:
        for plane in out:
            cv2.blur(plane, (window_px, window_px), dst=plane, borderType=cv2.BORDER_REPLICATE)
    return out


def symmetric_gradient(
    d: np.ndarray, d_se: np.ndarray, enough: np.ndarray, phis: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric part of the flow's gradient A from directional divergences (step 16):
    ``(A_xx, A_xy + A_yx, A_yy)`` ``(3, ...)`` float64, per point the weighted least squares
    solution of ``D_phi = A_xx cos^2 phi + (A_xy + A_yx) cos phi sin phi + A_yy sin^2 phi`` over
    the directions where ``enough`` (weights ``1 / d_se^2``), and the three variances of that
    solution (the diagonal of the inverse normal matrix); both NaN where fewer than three
    directions take part (or their system is singular). ``d``, ``d_se``, ``enough``:
    ``(n_phi, ...)``, ``phis`` ``(n_phi,)`` radians."""
    d = np.asarray(d, dtype=np.float64)
    d_se = np.asarray(d_se, dtype=np.float64)
    phis = np.asarray(phis, dtype=np.float64)
    if d.shape != d_se.shape or d.shape != np.shape(enough) or d.shape[0] != phis.shape[0]:
        raise ValueError(
            f"d, d_se and enough must be (n_phi, ...) with n_phi = {phis.shape[0]}, got "
            f"{d.shape}, {d_se.shape} and {np.shape(enough)}"
        )
    c, s = np.cos(phis), np.sin(phis)
    rows = np.stack([c * c, c * s, s * s], axis=-1)  # (n_phi, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        use = np.asarray(enough, bool) & np.isfinite(d) & np.isfinite(d_se) & (d_se > 0)
        w = np.where(use, 1.0 / np.where(use, d_se, 1.0) ** 2, 0.0)
    dw = np.where(use, d, 0.0) * w
    normal = np.einsum("j...,ja,jb->...ab", w, rows, rows)
    rhs = np.einsum("j...,ja->...a", dw, rows)
    count = use.sum(axis=0)
    # Scaled to unit diagonal before the determinant test, so the test does not depend on the
    # weights' units.
    diag = np.sqrt(np.abs(np.einsum("...aa->...a", normal)))
    diag = np.where(diag > 0, diag, 1.0)
    scaled = normal / diag[..., :, None] / diag[..., None, :]
    ok = (count >= 3) & (np.abs(np.linalg.det(scaled)) > 1e-9)
    safe = np.where(ok[..., None, None], scaled, np.eye(3))
    solved = np.linalg.solve(safe, (rhs / diag)[..., None])[..., 0] / diag
    variance = np.einsum("...aa->...a", np.linalg.inv(safe)) / diag**2
    return (
        np.moveaxis(np.where(ok[..., None], solved, np.nan), -1, 0),
        np.moveaxis(np.where(ok[..., None], variance, np.nan), -1, 0),
    )


def _credible_divergence(fit: dict[str, np.ndarray], params: DetectorParams) -> np.ndarray:
    """The D pass's directions whose D is credible (step 16): ``fit["enough"]`` where also
    ``|D| <= 2 max_image_motion_px / window_px + significance * stderr(D)``. A flow within the
    motion limit at both ends of the window changes by at most twice that limit across it;
    beyond, the D is a degenerate window's (measured: |D| of 40 / frame on the rig's wall, where
    the flow's gradient is 0.01 / frame) and, averaged over the window, would spread over its
    neighbours."""
    with np.errstate(invalid="ignore"):
        bound = 2.0 * params.max_image_motion_px / params.window_px
        return fit["enough"] & (np.abs(fit["d"]) <= bound + params.significance * fit["d_se"])


def fine_commutator(
    stack: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    shift: np.ndarray,
    flow: np.ndarray,
    margin: int,
    pool: int = 2,
    filtered: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    clipped: np.ndarray | None = None,
) -> np.ndarray:
    """The fine pass's commutator terms ``sigma^2 (A_xx, A_xy + A_yx, A_yy)`` ``(3, H, W)``
    float32 along ``flow`` (the first fine pass's, :func:`_fine_flow`): with
    ``params.commutator_from_divergence`` A's symmetric part from D measured by a D pass (step 16
    of the module docstring: the first fine pass's frames and blocks, the fine fit's model without
    step 15's terms), each block's A from its directions with enough data and a credible D (at
    least three), averaged over the fit's window by inverse variance; step 10's
    :func:`_commutator_terms` where fewer than half the window's blocks have an A; without the
    option step 10's terms everywhere. ``filtered``: the frames' :func:`_filter_all`, if already
    made; ``clipped``: as :func:`_accumulate`'s."""
    sigma = commutator_sigma_px(params)
    box = _commutator_terms(flow, sigma, params.window_px)
    if not params.commutator_from_divergence:
        return box
    _, height, width = stack.shape
    fit, fit_pool = _first_fine_fit(
        stack,
        replace(params, accelerating_flow=False),
        model,
        shift,
        flow,
        margin,
        pool,
        filtered,
        clipped,
        commutator=box,
        times=True,
        outputs=("d", "d_se"),
        affine_across=True,
    )
    credible = _credible_divergence(fit, params)
    planes, variance = symmetric_gradient(fit["d"], fit["d_se"], credible, params.phis)
    # Averaged over the fit's window (in blocks), as step 10's, each block weighted by the
    # inverse of its variance; none where fewer than half the window's blocks have it.
    known = np.isfinite(planes).all(axis=0)
    size = (fit["window"], fit["window"])

    def blur(image: np.ndarray) -> np.ndarray:
        return cv2.blur(image, size, borderType=cv2.BORDER_REPLICATE)

    count = blur(known.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        weight = np.where(known, 1.0 / np.where(known, variance, 1.0), 0.0)
        planes = np.stack(
            [
                blur(np.where(known, p * w, 0.0)) / blur(w)
                for p, w in zip(planes, weight, strict=True)
            ]
        )
        planes = np.where(count >= 0.5, planes * sigma**2, np.nan)
    if fit_pool == 1:
        return np.where(np.isfinite(planes), planes, box).astype(np.float32)
    # Where D cannot give A, step 10's terms averaged over the block.
    grid_h, grid_w = planes.shape[1:]
    padded = np.pad(
        box.astype(np.float64),
        ((0, 0), (0, grid_h * fit_pool - height), (0, grid_w * fit_pool - width)),
        mode="edge",
    )
    block_box = padded.reshape(3, grid_h, fit_pool, grid_w, fit_pool).mean(axis=(2, 4))
    planes = np.where(np.isfinite(planes), planes, block_box)
    return np.stack(
        [_resize(p.astype(np.float32), fit_pool, height, width, cv2.INTER_LINEAR) for p in planes]
    )


def _fit_directions(
    blocks: np.ndarray,
    region: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    window_px: int,
    pool: int = 2,
    outputs: tuple[str, ...] = ("d", "d_se", "a", "a_se", "n"),
    affine_across: bool = True,
    upsample: bool = True,
    penalty: float = _fit.ACROSS_TEST_PENALTY,
    other: np.ndarray | None = None,
    moves: tuple[float, float] = (0.0, 0.0),
) -> dict[str, np.ndarray] | tuple[dict[str, np.ndarray], ...]:
    """Windowed fits for every direction: D, its stderr, the offset a and its stderr, counts.

    ``affine_across``: the fine fit's window-affine across-flow, tested window by window when
    ``params.across_flow_test`` (module docstring, step 5); else the constant across-flow.
    ``outputs``: the names interpolated back to the pixels (with ``enough``), the others are
    dropped when ``pool`` > 1. ``upsample=False``: everything stays on the block grid, with
    ``window`` the window in blocks. With the samples' times in ``blocks``
    (:func:`_accumulate` with ``times``) the fit chooses per window whether the flow changes over
    the frames (step 13); ``penalty``: Akaike's penalty per parameter of the per-window choices
    (:func:`divergence._fit.directional_fits`). ``other``: a second run's block sums, fitted
    with ``blocks`` as one, the samples' times moved by ``moves`` (:func:`time_moves`; the sums
    of :func:`divergence._fit.combine_runs`):
    the result is then the fits of the whole window, of ``blocks`` and of ``other``, in that
    order (:func:`divergence._fit.directional_fits` with ``halves``, one pass).

    ``blocks``: the block sums of :func:`_accumulate` over ``pool x pool`` pixel blocks (each
    sample then sits at its block's centre, at most ``(pool - 1) / sqrt(2)`` px from where it was,
    against a window spread of ``window_px / sqrt(12)``); ``region`` ``(H, W)`` its sampling
    region. The fit runs on the block grid with a window of ``window_px / pool`` blocks and the
    results are interpolated back to the pixels: the fit costs ``pool^2`` times less.
    """
    height, width = region.shape
    grid_h, _, _, grid_w = blocks.shape
    x = np.arange(grid_w) * float(pool) + (pool - 1) / 2.0 - (width - 1) / 2.0
    y = np.arange(grid_h) * float(pool) + (pool - 1) / 2.0 - (height - 1) / 2.0
    pooled_window = max(5, round(window_px / pool) | 1)
    # Only what is asked for is solved (D and its stderr, and / or the offset and its stderr).
    solve_for = tuple(
        k for k, names in (("d", ("d", "d_se")), ("a", ("a", "a_se"))) if set(names) & set(outputs)
    ) or ("d", "a")
    options = {
        "affine_across": affine_across,
        "across_test": affine_across and params.across_flow_test,
        "offset_variance": _accumulation.offset_variance(pool),
        "solve_for": solve_for,
        "changing_flow": blocks.shape[2] == _accumulation.N_TIME_BLOCK_SUMS,
        "penalty": penalty,
    }
    # The accelerating flow's candidate (step 15): the fine fit's D only, with the affine
    # across-flow and the time slopes.
    options["accelerating"] = bool(
        params.accelerating_flow and options["changing_flow"] and affine_across and "d" in solve_for
    )
    common = (x, y, pooled_window, params.phis, model.correlation, model.sigma_t)
    if other is None:
        fits = (_fit.directional_fits(blocks, *common, **options),)
    else:
        fits = _fit.directional_fits(blocks, *common, halves=(other, moves), **options)
    # Data sufficiency: enough samples, and a window that is not one-sided: the centroid of the
    # part of the window where samples can exist (away from the border, shifted samples inside)
    # lies within a quarter window of p, so the estimate interpolates and does not extrapolate.
    support = _masks.block_counts(region, pool)
    moments = np.stack([support, support * x[None, :], support * y[:, None]], axis=-1)
    s0, sx, sy = np.moveaxis(_fit.box_sum(moments, pooled_window), -1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cx = sx / s0 - x[None, :]
        cy = sy / s0 - y[:, None]
    one_sided = ~(np.hypot(cx, cy) <= window_px / 4.0)
    results = []
    for fit in fits:
        out = dict(zip(_fit.DIRECTIONAL_FIT, fit, strict=True))
        # Finite where the window's system is regular (D and a share it: NaN together).
        key = "d" if "d" in solve_for else "a"
        enough = (out["n"] >= model.min_samples) & np.isfinite(out[key])
        enough &= np.isfinite(out[key + "_se"]) & ~one_sided[None]
        out["enough"] = enough
        if pool == 1 or not upsample:
            out["window"] = pooled_window
        else:
            out = _to_pixels(out, outputs, pool, height, width)
        results.append(out)
    return results[0] if other is None else tuple(results)


def _to_pixels(
    out: dict[str, np.ndarray], names: tuple[str, ...], pool: int, height: int, width: int
) -> dict[str, np.ndarray]:
    """The block-grid fit ``out`` (``names`` and ``enough``) interpolated back to the ``(H, W)``
    pixels (pool 2; pool 1 is the pixel grid already)."""
    if pool == 1:
        return {name: out[name] for name in (*names, "enough")}
    if pool != 2:
        raise ValueError(f"pool must be 1 or 2, got {pool!r}")
    enough = out["enough"]
    full = {name: _resample.upsample2(out[name], enough, height, width) for name in names}
    full["enough"] = _resample.nearest2(enough, height, width)  # pixel p lies in block p // 2
    return full


def _resize(image: np.ndarray, factor: int, height: int, width: int, interpolation: int):
    """Block grid back to pixels (block centres at ``factor j + (factor - 1) / 2``), cropped."""
    big = cv2.resize(
        image, (image.shape[1] * factor, image.shape[0] * factor), interpolation=interpolation
    )
    return big[:height, :width]


def _global_motion_px(
    frames: np.ndarray, params: DetectorParams, half_res: np.ndarray | None = None
) -> float:
    """RMS image motion (px / frame) from a quarter-resolution copy (module docstring, Limits).

    Measured on three frame triplets (start, middle, end of the sequence); the median is
    returned: the sequence's typical motion (an approach speeds up towards its end, where the
    pixels beyond the limit are refused one by one by the coarse flow). ``half_res``: the
    frames already reduced once by ``cv2.pyrDown`` (the coarse pass's), or None.
    """
    levels = 2
    model = error_model(params, 3)
    margin = _border_margin(params)
    n = frames.shape[0]
    measured = []
    for centre in sorted({1, n // 2, n - 2}):
        if half_res is None:
            small = [cv2.pyrDown(f) for f in frames[centre - 1 : centre + 2]]
        else:
            small = half_res[centre - 1 : centre + 2]
        for _ in range(levels - 1):
            small = [cv2.pyrDown(f) for f in small]
        prev, mid, nxt = (_filters.smooth(f, params.smoothing_sigma_px) for f in small)
        gx, gy = _filters.gradients(small[1], params.smoothing_sigma_px)
        inner = (slice(margin, mid.shape[0] - margin), slice(margin, mid.shape[1] - margin))
        g2 = (gx * gx + gy * gy)[inner]
        st = ((nxt - prev) * 0.5)[inner]
        ok = g2 >= model.gradient_floor**2
        sum_g2 = float(g2[ok].sum())
        if sum_g2 <= 0.0:
            continue
        signal = max(float((st[ok] ** 2).sum()) - int(ok.sum()) * model.sigma_t**2, 0.0)
        measured.append(2**levels * float(np.sqrt(2.0 * signal / sum_g2)))
    return float(np.median(measured)) if measured else 0.0


def _upsample_flow(flow: np.ndarray, height: int, width: int) -> np.ndarray:
    scale_x = width / flow.shape[2]
    scale_y = height / flow.shape[1]
    u = cv2.resize(flow[0].astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    v = cv2.resize(flow[1].astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    out = np.empty((2, height, width), dtype=np.float32)  # float32: what the kernels read
    np.multiply(u, np.float32(scale_x), out=out[0])
    np.multiply(v, np.float32(scale_y), out=out[1])
    return out


# ----------------------------------------------------------------------------- measurement


def _coarse_flow(
    stack: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    levels: int,
    coarse: np.ndarray | None = None,
) -> np.ndarray:
    """Local mean flow ``(2, H, W)`` (px / frame at the resolution of ``stack``) from ``levels``
    pyrDown levels, coarsest first: each level is shifted by the flow of the one below it.
    ``coarse``: ``stack`` reduced once by ``cv2.pyrDown``, if already made."""
    _, height, width = stack.shape
    if coarse is None:
        coarse = _pyr_down(stack)
    coarse_window = max(5, (params.window_px // 2) | 1)
    shift = flow = None
    if levels > 1:
        flow = _coarse_flow(coarse, params, model, levels - 1)
        shift = _resample.rounded_shift(flow)
    # A coarse pass only places the shift (the finer pass measures what it leaves), so every
    # other central frame is enough for it.
    margin = _border_margin(params)
    (blocks,), region = _accumulate(
        coarse,
        params,
        model.gradient_floor,
        shift,
        flow,
        margin,
        frame_step=2,
        noise_gradient_sigma=model.sigma_grad,
    )
    # The coarse pass needs only the offsets a: the constant across-flow fit suffices there.
    fit = _fit_directions(
        blocks, region, params, model, coarse_window, outputs=("a", "a_se"), affine_across=False
    )
    flow = _fit.flow_from_offsets(
        fit["a"], fit["a_se"], fit["enough"], params.phis, 3 * coarse_window
    )
    return _upsample_flow(flow, height, width)


def _first_fine_fit(
    stack: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    shift: np.ndarray,
    flow: np.ndarray,
    margin: int,
    pool: int,
    filtered: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    clipped: np.ndarray | None,
    *,
    commutator: bool | np.ndarray,
    times: bool,
    outputs: tuple[str, ...],
    affine_across: bool,
) -> tuple[dict[str, np.ndarray], int]:
    """The fit of a first fine pass (steps 10 and 16) and its block size: every
    ``_FINE_FLOW_STEP``-th central frame accumulated along ``shift`` and ``flow`` on 4 x 4-pixel
    blocks when the fine pass's ``pool`` is 2 (on its own blocks otherwise), and fitted on the
    block grid with the data-sufficiency count scaled to the frames used, so that a window has
    enough data here where it would with all frames at the same density of samples.
    ``commutator``, ``times``: as :func:`_accumulate`'s; ``outputs``, ``affine_across``: as
    :func:`_fit_directions`'s."""
    fit_pool = 4 if pool == 2 else pool
    (blocks,), region = _accumulate(
        stack,
        params,
        model.gradient_floor,
        shift,
        flow,
        margin,
        frame_step=_FINE_FLOW_STEP,
        pool=fit_pool,
        noise_gradient_sigma=model.sigma_grad,
        commutator=commutator,
        filtered=filtered,
        clipped=clipped,
        times=times,
    )
    central = central_frames(stack.shape[0])
    used = len(central[::_FINE_FLOW_STEP]) / len(central)
    fit = _fit_directions(
        blocks,
        region,
        params,
        replace(model, min_samples=model.min_samples * used),
        params.window_px,
        pool=fit_pool,
        outputs=outputs,
        affine_across=affine_across,
        upsample=False,
    )
    return fit, fit_pool


def _fine_flow(
    stack: np.ndarray,
    params: DetectorParams,
    model: _ErrorModel,
    shift: np.ndarray,
    flow: np.ndarray,
    margin: int,
    pool: int = 2,
    filtered: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    clipped: np.ndarray | None = None,
) -> np.ndarray:
    """The flow ``(2, H, W)`` px / frame of a first fine pass (step 10 of the module docstring):
    the fine accumulation of every other central frame along ``shift`` and the coarse ``flow``,
    the constant across-flow fit on 4 x 4-pixel blocks when the fine pass's ``pool`` is 2 (on its
    own blocks otherwise; only the offsets a are used) and the offsets combined as in the coarse
    pass, then interpolated back to the pixels. ``stack`` ``(N, H, W)`` float32 at the working
    level; ``filtered``: its :func:`_filter_all`, if already made."""
    _, height, width = stack.shape
    fit, fit_pool = _first_fine_fit(
        stack,
        params,
        model,
        shift,
        flow,
        margin,
        pool,
        filtered,
        clipped,
        commutator=_COMMUTATOR,
        times=False,
        outputs=("a", "a_se"),
        affine_across=False,
    )
    refined = _fit.flow_from_offsets(
        fit["a"], fit["a_se"], _credible_offsets(fit, shift, params, fit_pool), params.phis,
        3 * fit["window"],
    )  # fmt: skip
    if fit_pool == 1:
        return refined.astype(np.float32)
    return np.stack(
        [_resize(f.astype(np.float32), fit_pool, height, width, cv2.INTER_LINEAR) for f in refined]
    )


def _credible_offsets(
    fit: dict[str, np.ndarray], shift: np.ndarray, params: DetectorParams, pool: int
) -> np.ndarray:
    """The first fine pass's directions whose offset is credible (step 10 of the module
    docstring): ``fit["enough"]`` where also ``|a_j - e_j . s| <= residual_motion +
    significance * stderr(a_j)``, s the integer shift averaged over the ``pool x pool`` block.
    The coarse-to-fine step leaves the fine pass at most the residual motion
    (:func:`residual_motion_px`); an offset further from the shift than that and its own
    standard errors allow is a degenerate window's (measured: -64 +- 3.8 px / frame where the
    flow was -0.41, a brick rolling at 4 grey levels), and the flow comes from the other
    directions and the neighbouring blocks instead (:func:`divergence._fit.flow_from_offsets`)."""
    a, a_se, enough = fit["a"], fit["a_se"], fit["enough"]
    grid_h, grid_w = a.shape[1:]
    height, width = shift.shape[1:]
    padded = np.pad(
        shift.astype(np.float64),
        ((0, 0), (0, grid_h * pool - height), (0, grid_w * pool - width)),
        mode="edge",
    )
    mean = padded.reshape(2, grid_h, pool, grid_w, pool).mean(axis=(2, 4))
    cos_phi, sin_phi = (f(params.phis)[:, None, None] for f in (np.cos, np.sin))
    along = cos_phi * mean[0] + sin_phi * mean[1]
    with np.errstate(invalid="ignore"):
        credible = np.abs(a - along) <= residual_motion_px(params) + params.significance * a_se
    return enough & credible


def _pyramid_blur_px2(blur_px2: float, levels: int) -> float:
    """A frame's blur (px^2 per axis) after ``levels`` cv2.pyrDown steps, in their pixels: each
    adds its binomial kernel's variance (1 px^2) and halves the lengths."""
    for _ in range(levels):
        blur_px2 = (blur_px2 + 1.0) / 4.0
    return blur_px2


def _pyr_down(stack: np.ndarray) -> np.ndarray:
    """Every frame of ``(N, H, W)`` reduced once by ``cv2.pyrDown``."""
    first = cv2.pyrDown(stack[0])
    out = np.empty((stack.shape[0], *first.shape), dtype=first.dtype)
    out[0] = first
    for i in range(1, stack.shape[0]):
        cv2.pyrDown(stack[i], dst=out[i])
    return out


def _measure(
    stack: np.ndarray,
    params: DetectorParams,
    n_frames: int,
    half_res: np.ndarray | None = None,
    estimate_noise: bool = False,
    clipped: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Coarse passes, shift, fine pass at the working level: (D, stderr, enough, too_fast, the
    noise std used by the fine pass, the largest measured gain rate |g_0| in 1 / frame, 0 without
    photometric normalisation). ``half_res``: ``stack`` reduced once by ``cv2.pyrDown``,
    if already made. ``estimate_noise``: ``params.noise_sigma_grey`` is a provisional upper
    bound (:func:`divergence.noise.provisional_noise_sigma`) for the coarse pass; the fine pass
    uses the motion-compensated estimate along the coarse flow."""
    _, height, width = stack.shape
    model = error_model(params, n_frames)
    margin = _border_margin(params)
    fine_pool = 2 if params.pyramid_level == 0 else 1
    shift = flow = None
    too_fast = np.zeros((height, width), dtype=bool)
    if params.coarse_to_fine:
        flow = _coarse_flow(stack, params, model, params.coarse_levels, half_res)
        shift = _resample.rounded_shift(flow)
        too_fast = _masks.faster_than(flow, params.max_image_motion_px)
    gain_rate = 0.0
    if params.photometric_normalisation:
        if half_res is None:
            half_res = _pyr_down(stack)
        if flow is None:
            flow = np.zeros((2, height, width), dtype=np.float32)
        stack, gains, noise_scale = photometric.normalise(
            stack, half_res, flow, params.smoothing_sigma_px, margin
        )
        for _ in range(_PHOTOMETRIC_ITERATIONS - 1):
            # The coarse flow absorbed part of the brightness change: measure it again on the
            # normalised frames, and what gain is left.
            half_res = _pyr_down(stack)
            if params.coarse_to_fine:
                flow = _coarse_flow(stack, params, model, params.coarse_levels, half_res)
                shift = _resample.rounded_shift(flow)
                too_fast = _masks.faster_than(flow, params.max_image_motion_px)
            stack, more, scale = photometric.normalise(
                stack, half_res, flow, params.smoothing_sigma_px, margin
            )
            gains = gains + more
            noise_scale *= scale
        if params.coarse_to_fine:
            # The gain along the fine pass's flow, its commutator taken out (the flow from a
            # first fine pass; the coarse flow's error reads as a gain: divergence.photometric).
            for _ in range(_PHOTOMETRIC_FINE_ITERATIONS):
                refined = _fine_flow(
                    stack, params, model, shift, flow, margin, fine_pool, clipped=clipped
                )
                half_res = _pyr_down(stack)
                stack, more, scale = photometric.normalise(
                    stack,
                    half_res,
                    refined,
                    params.smoothing_sigma_px,
                    margin,
                    commutator=_commutator_terms(refined, 1.0, params.window_px),
                    pixel_blur_px2=params.pixel_blur_px2,
                )
                gains = gains + more
                noise_scale *= scale
        gain_rate = float(np.abs(gains[:, 0]).max(initial=0.0))
        if not estimate_noise:
            # Frame k's noise is sigma / G_k: the given value scaled by max 1 / G, an upper bound.
            params = replace(params, noise_sigma_grey=params.noise_sigma_grey * noise_scale)
            model = error_model(params, n_frames)
    if estimate_noise:
        # A floor against a degenerate estimate (noise-free synthetic frames): 1e-3 grey.
        sigma = max(noise.estimate_noise_sigma(stack, flow, margin=margin), 1e-3)
        params = replace(params, noise_sigma_grey=sigma)
        model = error_model(params, n_frames)
        if params.coarse_to_fine and _COARSE_AGAIN:
            # The coarse pass ran on the provisional upper bound (its gradient floor too high):
            # again with the estimate, for the shift and the motion limit.
            flow = _coarse_flow(stack, params, model, params.coarse_levels, half_res)
            shift = _resample.rounded_shift(flow)
            too_fast = _masks.faster_than(flow, params.max_image_motion_px)
    filtered = None
    if params.coarse_to_fine:
        # The flow from a first fine pass: the across-flow, errors-in-variables and commutator
        # terms take the flow of a first fine pass; the shift (and so the sampling region) stays
        # the coarse one. Both passes read the same filtered frames.
        filtered = _filter_all(stack, params)
        flow = _fine_flow(stack, params, model, shift, flow, margin, fine_pool, filtered, clipped)
    terms = (
        fine_commutator(stack, params, model, shift, flow, margin, fine_pool, filtered, clipped)
        if _COMMUTATOR and flow is not None
        else None
    )
    runs = fine_runs(n_frames, params)
    parts, region = _accumulate(
        stack,
        params,
        model.gradient_floor,
        shift,
        flow,
        margin,
        pool=fine_pool,
        noise_gradient_sigma=model.sigma_grad,
        commutator=terms if terms is not None else False,
        filtered=filtered,
        clipped=clipped,
        times=params.changing_flow,
        runs=runs,
    )
    fit = fine_estimate(parts, runs, region, params, model, fine_pool)
    return (
        fit["d"],
        fit["d_se"],
        fit["enough"],
        too_fast,
        float(params.noise_sigma_grey),
        gain_rate,
    )


# ----------------------------------------------------------------------------- public


def detect(
    frames: np.ndarray,
    intrinsics: object,
    *,
    speed_m_per_frame: float,
    params: DetectorParams = DetectorParams(),
    levels: HazardLevels = _DEFAULT_LEVELS,
) -> Detection:
    """Directional divergence and hazard map of a grey sequence (paper Sec. II-III).

    Parameters
    ----------
    frames : array_like, shape (N, H, W)
        Grey levels, uint8 or float on the 0..255 scale the noise model assumes, N >= 3; or a
        sequence of equal ``(H, W)`` arrays.
    intrinsics : array_like, shape (3, 3), or an object with ``.K``
        The camera matrix K [px], checked against the frame size (the detector itself needs no
        calibration).
    speed_m_per_frame : float
        The known forward speed [m / frame]; it sets the hazard levels' divergence thresholds.
    params : DetectorParams
        The detector's tunables.
    levels : divergence.hazard.HazardLevels
        The danger and caution distances [m].

    Returns
    -------
    Detection
        D_phi ``(n_phi, H, W)`` [1 / frame], its standard error, where it is informative, and the
        hazard labels ``(H, W)``. The frames enter through the temporal stencil at the
        :func:`central_frames`.

    Raises
    ------
    ValueError
        On bad input (shape, type, too small for the window, non-finite values), or when the
        image moves faster than ``params.max_image_motion_px``.

    Examples
    --------
    A textured plane zooming by 0.4 % per frame about the principal point: its divergence is
    ``0.004 / (1 + 0.004 k)``, about 0.0039 / frame, in every direction.

    >>> import cv2
    >>> import numpy as np
    >>> texture = cv2.GaussianBlur(np.random.default_rng(0).normal(128, 40, (96, 128)), (0, 0), 1.5)
    >>> zoom = [cv2.getRotationMatrix2D((63.5, 47.5), 0, 1 + 0.004 * k) for k in range(8)]
    >>> frames = np.stack([cv2.warpAffine(texture, m, (128, 96)) for m in zoom]).astype(np.float32)
    >>> k_matrix = np.array([[240.0, 0, 63.5], [0, 240.0, 47.5], [0, 0, 1]])
    >>> found = detect(frames, k_matrix, speed_m_per_frame=0.003)
    >>> found.divergence.shape, found.labels.shape
    ((4, 96, 128), (96, 128))
    >>> bool(abs(np.nanmedian(found.divergence) - 0.0039) < 0.0005)
    True
    """
    if not isinstance(params, DetectorParams):
        raise ValueError(f"params must be a DetectorParams, got {type(params).__name__}")
    if not isinstance(levels, HazardLevels):
        raise ValueError(f"levels must be a HazardLevels, got {type(levels).__name__}")
    raw = _frames_array(frames)
    stack = check_frames(raw)
    n_frames, height, width = stack.shape
    check_intrinsics(intrinsics, height, width)
    _, d_caution = levels.thresholds_per_frame(speed_m_per_frame)
    margin = _border_margin(params)
    smallest = (
        2**params.pyramid_level * 2 * (params.window_px // 2**params.pyramid_level + 2 * margin)
    )
    if min(height, width) < smallest:
        raise ValueError(
            f"frames must be at least {smallest} px on each side for a {params.window_px} px "
            f"window, pyramid level {params.pyramid_level} and a coarse pass, got "
            f"{width} x {height}"
        )
    # The working level: pyramid_level pyrDown steps; lengths and noise rescale with it.
    work, level_params = stack, params
    scale = 2**params.pyramid_level
    if params.pyramid_level:
        for _ in range(params.pyramid_level):
            work = _pyr_down(work)
        level_params = replace(
            params,
            window_px=max(5, round(params.window_px / scale) | 1),
            max_image_motion_px=params.max_image_motion_px / scale,
            pixel_blur_px2=_pyramid_blur_px2(params.pixel_blur_px2, params.pyramid_level),
        )
        if params.noise_sigma_grey is not None:
            level_params = replace(
                level_params,
                noise_sigma_grey=params.noise_sigma_grey
                * _PYRDOWN_NOISE_GAIN**params.pyramid_level,
            )
    estimate = params.noise_sigma_grey is None
    if estimate:
        if n_frames < 5:
            raise ValueError(
                f"noise_sigma_grey=None (estimated from the frames) needs at least 5 frames, got "
                f"{n_frames}"
            )
        # Working-level noise, measured there: an upper bound for the coarse pass first.
        provisional = noise.provisional_noise_sigma(work, margin=_border_margin(level_params))
        level_params = replace(level_params, noise_sigma_grey=max(provisional, 1e-3))

    # The coarse pass's half-resolution frames, made once (the motion check uses three triplets).
    half_res = _pyr_down(work) if params.coarse_to_fine else None
    motion = scale * _global_motion_px(work, level_params, half_res)
    if motion > params.max_image_motion_px:
        raise ValueError(
            f"image motion too fast: about {motion:.2f} px / frame RMS, the detector handles up "
            f"to max_image_motion_px = {params.max_image_motion_px} px / frame (take frames closer "
            "in time or move slower)"
        )
    # At pyramid_level > 0 a sample averages many pixels and a clipped one's share is diluted;
    # the mask carried through pyrDown's support dropped most samples where clipping is scattered
    # (a 4.4 %-clipped approach: informative 0.71 -> 0.03), so it is made at full resolution only.
    clipped = (
        clipped_mask(raw, params.smoothing_sigma_px)
        if params.drop_clipped and params.pyramid_level == 0
        else None
    )
    divergence, stderr, enough, too_fast, sigma, gain_rate = _measure(
        work, level_params, n_frames, half_res, estimate_noise=estimate, clipped=clipped
    )
    level_params = replace(level_params, noise_sigma_grey=sigma)
    thresholds = derived_thresholds(
        level_params,
        speed_m_per_frame=speed_m_per_frame,
        levels=levels,
        n_frames=n_frames,
    )
    thresholds["working_scale"] = (float(scale), "full-resolution px per working px")
    thresholds["measured_rms_motion"] = (motion, "px / frame")
    thresholds["noise_sigma_estimated"] = (float(estimate), "1 if estimated from the frames")
    if estimate:
        thresholds["noise_sigma_provisional"] = (provisional, "grey level")
    if params.photometric_normalisation:
        thresholds["photometric_gain_rate_max"] = (gain_rate, "1 / frame")
    if params.pyramid_level:
        divergence, stderr = (
            np.stack(
                [_resize(v.astype(np.float32), scale, height, width, cv2.INTER_LINEAR) for v in a]
            )
            for a in (np.where(enough, divergence, 0.0), np.where(enough, stderr, 0.0))
        )
        enough, too_fast = (
            np.stack(
                [
                    _resize(m.astype(np.uint8), scale, height, width, cv2.INTER_NEAREST) > 0
                    for m in a
                ]
            )
            for a in (enough, too_fast[None])
        )
        divergence, stderr = divergence.astype(np.float64), stderr.astype(np.float64)
        too_fast = too_fast[0]
    # Where the data do not suffice there is no estimate (NaN), whatever the fit returned.
    divergence, stderr, informative = _masks.finish(
        divergence, stderr, enough, too_fast, params.significance, d_caution
    )
    labels = label_hazard(
        divergence,
        speed_m_per_frame=speed_m_per_frame,
        levels=levels,
        informative=informative,
    )
    return Detection(
        divergence=divergence,
        stderr=stderr,
        informative=informative,
        labels=labels,
        phis=params.phis.copy(),
        thresholds=thresholds,
        frames_used=len(central_frames(n_frames)),
    )
