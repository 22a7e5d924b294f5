"""Material-profile variables at the robot pose, from a height map (SPEC pipeline 6).

:mod:`dozervision.profile.variables`: the variables, pure functions of a height map, poses and
the robot geometry, for one pose or arrays of poses, by the exact area-weighted method or the
fast one (:mod:`dozervision.profile.fast`: prefix tables along the regions' edges, the same
numbers); :mod:`dozervision.profile.aux_run`: ``dozervision aux``; :mod:`dozervision.profile.plot`:
its ``--plot`` picture.
"""
