"""Laser scanning: stripe extraction and its centre estimators, laser planes, triangulation,
laser calibration and its files, scan directories, the scan -> height-map pipeline, height maps
and their comparison."""

ESTIMATOR_NAMES: tuple[str, ...] = ("centroid", "mean", "gauss3", "steger")
"""The stripe-centre estimators of :mod:`dozervision.laser.estimators`, the default first. Named
here, where nothing is imported, so the rig config's check and the commands' ``--help`` list
them without loading numpy or OpenCV; ``estimators`` refuses to load if its table differs."""
