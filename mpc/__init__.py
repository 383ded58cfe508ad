"""Surge, sway and yaw-rate tracking controllers (issue: model-predictive tracking)."""
