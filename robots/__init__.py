"""The simulated rig: a UR10 in PyBullet carrying an eye-in-hand camera through textured scenes.

Public names (import them from their modules):

- ``robots.camera``: ``Intrinsics`` (``.K``, ``from_fov``, ``default()``: 320 x 210, 30 deg),
  ``project``, ``opengl_projection_matrix``, ``opengl_view_matrix``.
- ``robots.textures``: ``TEXTURE_FAMILIES`` ("bark", "brick", "stone"), ``make_texture``.
- ``robots.scene``: ``Obstacle``, ``Background``, ``Scene``, ``fig2_scene``, ``gap_scene``,
  ``build_scene``.
- ``robots.render``: ``connect`` (a DIRECT client, always disconnected), ``Renderer``, ``Frame``;
  ``robots.flicker``: ``subpixel_flicker``; ``python -m robots.render_benchmark`` times them.
- ``robots.arm``: ``load_pinocchio``, ``load_pybullet``, ``CameraMount`` (the camera 0.15 m ahead
  of the flange), ``seed_configuration`` (the IK seed; ``control.ik.initial_configuration``
  solves the start pose from it). ``python -m robots.reach``: the reach study (docs/rig.md).
- ``robots.contacts``: ``check_contacts``.
- ``robots.capture``: ``capture``, ``Rig`` (closed-loop session), ``Capture``, ``RigSettings``;
  ``python -m robots.capture`` writes one capture.

Conventions: see ``divergence`` (OpenCV camera frame, depth along the optical axis, per-frame
twists). World frame z up, metres; the arm's base at the origin. Poses are 4 x 4 homogeneous
matrices named ``a_T_b`` (maps b coordinates to a), metres and radians. Quaternions at the
PyBullet boundary are (x, y, z, w). docs/rig.md and docs/rendering.md explain the choices.
"""

from robots._output import captured as _captured

# PyBullet prints its build time at C level when it is imported: keep it in the log.
with _captured(stdout=False):
    import pybullet as _pybullet  # noqa: F401
