"""Camera trajectories, Pinocchio inverse kinematics, and the paper's navigation rule.

Public names (import them from their modules):

- ``control.trajectories``: ``CameraTrajectory``, ``forward``, ``parallel``, ``pan``, ``tilt``,
  ``roll``, ``compose``, ``concatenate``, ``from_twist``, ``default_start_pose`` (per-frame twists:
  ``divergence.ground_truth.camera_twists``).
- ``control.ik``: ``solve_trajectory``, ``solve_pose``, ``IKSettings``, ``IKSolution``, ``IKError``.
- ``control.navigation``: ``NavigationParams``, ``hazard_indices``, ``choose_section``,
  ``heading_change_rad``, ``yawed`` (the paper's 3 x 3 rule, Sec. III).

Never imports PyBullet. Poses are 4 x 4 homogeneous matrices named ``a_T_b``, metres and radians.
"""
