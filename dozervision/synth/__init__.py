"""The synthetic rig: exact, anti-aliased camera images with known ground truth.

Layers, so later scenes (robot targets, laser scans) can plug in:

* :mod:`.render` - supersampled camera rays (lens distortion included), the sensor model
  (optical blur, vignetting, noise, 8-bit quantisation) and uneven lighting. A scene is a
  function of rays.
* :mod:`.planar` - textures on planes (chessboards) rendered through those rays.
* :mod:`.rigs` - the true cameras of the synthetic reference rig.
* :mod:`.store` - the cache of data sets on disk.
* :mod:`.datasets` - seeded chessboard image sets written to disk with their ground truth.
* :mod:`.tracking` - the robot's targets under the tracking camera, and tracking sequences.
* :mod:`.scan` - laser scans of known height fields under the scan camera.
* :mod:`.evaluate` - measured results against the ground truth.
"""
