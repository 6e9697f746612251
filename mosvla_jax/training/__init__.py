"""Training: data setup, train state and step, coefficient calibration, checkpoints, the loop."""
