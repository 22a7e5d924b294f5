"""Laser scanning: stripe extraction, laser planes, triangulation, laser calibration, scan
directories, height maps."""
