"""Pure computation for i2ACR: features, plane regions, plane matching, homography pose,
absolute scale, ACR policies and metrics. No hardware and no I/O beyond images handed in.

Pose convention everywhere: ``T_a_b`` maps points from frame b to frame a, X_a = R X_b + t.
The relative pose returned by the estimators is ``T_cur_ref``: X_cur = R X_ref + t.
"""
