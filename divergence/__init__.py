"""Directional divergence of image flow: theory, analytic ground truth, the detector, hazard maps.

This package sees frames and numbers only: it never imports PyBullet or Pinocchio.

Public names (import them from their modules):

- ``divergence.ground_truth``: ``motion_field``, ``directional_divergence``,
  ``depth_discontinuities``, ``camera_twist``, ``camera_twists``, ``accumulated_divergence``,
  ``ground_truth_labels``, ``flow_discontinuity_band``, ``spherical_divergence_of_flow``.
- ``divergence.detection``: ``Detection``, the type both detectors return.
- ``divergence.detector``: ``detect``, ``DetectorParams``, ``central_frames`` (``Detection`` too).
- ``divergence.baseline``: ``detect_dis``, ``BaselineParams`` (OpenCV DIS, the dense-flow baseline).
- ``divergence.hazard``: ``Hazard``, ``HazardLevels``, ``TimeToContactLevels``, ``label_hazard``,
  ``hazard_image``, ``time_to_contact_s``, ``grid_hazard_indices``, ``choose_section``.
- ``divergence.stream``: ``StreamingDetector``, ``StreamWindow``; ``python -m divergence.stream``
  runs it over a video or a folder of images (docs/stream.md).
- ``divergence.scoring``: ``score_hazard_map``, ``agreement``, ``interior``.
- ``python -m divergence.benchmark``: detector vs DIS, ms per frame, side by side.

Conventions (used by every module here):

- Camera frame: OpenCV. x right, y down, z forward along the optical axis.
- Pixels (u, v): u is the column, v the row, origin at the top-left pixel's centre.
  Centred coordinates x = u - cx, y = v - cy (pixels).
- Intrinsics: a 3 x 3 camera matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels).
  Functions accept a numpy array, or any object with a ``K`` attribute holding one.
- Depth Z: metres along the optical axis (a z-buffer value), never range along the ray.
- Camera motion between frames k and k+1: the twist ``log6(camera_k_T_camera_k+1)``, expressed in
  camera frame k; linear part T in metres per frame, angular part Omega in radians per frame.
  So image flow is in pixels per frame and divergence in 1 / frame.
- Flow arrays: shape ``(2, H, W)``; ``[0]`` is u (horizontal, +x), ``[1]`` is v (vertical, +y).
- Directions phi: radians from the image x axis towards +y. ``D_phi = D_{phi + pi}``, so K principal
  directions cover ``[0, pi)``. Directional divergence stacks are ``(len(phis), H, W)``.
- Hazard labels: :class:`divergence.hazard.Hazard` codes in ``uint8`` arrays of shape ``(H, W)``.
"""
