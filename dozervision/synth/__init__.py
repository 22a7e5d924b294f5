"""The synthetic rig: exact, anti-aliased camera images with known ground truth.

Layers, so later scenes (robot targets, laser scans) can plug in:

* :mod:`.render` - supersampled camera rays (lens distortion included) and the sensor model
  (optical blur, vignetting, noise, 8-bit quantisation). A scene is a function of rays.
* :mod:`.planar` - textures on planes (chessboards) rendered through those rays.
* :mod:`.rigs` - the true cameras of the synthetic reference rig.
* :mod:`.datasets` - seeded image sets written to disk with their ground truth, cached.
"""
