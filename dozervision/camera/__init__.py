"""Camera calibration: the camera model, chessboards, intrinsics, the floor pose, camera files,
and the calibration runs over image files."""
