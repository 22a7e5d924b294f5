"""Target tracking: target detection, the tracker, frame sources, pose log, preview, the session."""
