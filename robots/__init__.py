"""The simulated rig: a UR arm in PyBullet carrying an eye-in-hand camera through textured scenes.

Conventions: see ``divergence`` (OpenCV camera frame, depth along the optical axis, per-frame twists).
Poses are 4 x 4 homogeneous matrices named ``a_T_b`` (maps b coordinates to a), metres and radians.
Quaternions at the PyBullet boundary are (x, y, z, w).
"""
