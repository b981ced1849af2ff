"""Camera trajectories, Pinocchio inverse kinematics, and the paper's navigation rule.

Never imports PyBullet. Poses are 4 x 4 homogeneous matrices named ``a_T_b``, metres and radians.
"""
