"""State estimation with the learned model (issue: uncertainty-aware UKF)."""
