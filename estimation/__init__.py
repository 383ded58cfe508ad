"""State estimation with the learned model: ``auv estimate`` and the closed loop's ``--estimator``.

ukf.py (filterpy's UKF, batched sigma points, robust numerics), process.py (learned / plant /
random-walk process models), estimators.py (the protocol and the registry by name), metrics.py
(RMSE, NEES, NIS, coverage), tuning.py (the calibration grid for the fixed Q and the learned scale), runner.py (filters
stepped side by side along a sensor record).
"""
