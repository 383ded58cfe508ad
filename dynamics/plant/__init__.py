"""The simulated vehicle: Dagon's parameters and their checks (params), its equations of motion and
RK4 integration (equations), the calibration on a log (calibration), faults, current and payload
presets (scenarios), the DVL and gyro (sensors), and open-loop logs (simulate)."""
