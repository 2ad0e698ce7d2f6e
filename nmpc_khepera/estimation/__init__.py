"""Position estimation: synthetic camera, detectors, calibration and Kalman filters."""
