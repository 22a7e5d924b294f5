"""Material-profile variables at the robot pose, from a height map (SPEC pipeline 6).

:mod:`dozervision.profile.variables` is the exact area-weighted method: pure functions of a
height map, poses and the robot geometry, for one pose or arrays of poses.
"""
