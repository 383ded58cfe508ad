"""Model-predictive tracking of surge, sway and yaw rate: references, the sampling MPC (MPPI, CEM),
the linearised CasADi MPC and baseline controllers, all behind ``mpc.base.Controller`` and
registered by name in ``mpc.base.CONTROLLERS``."""

from . import baselines, linear, mppi  # noqa: F401  (registers the controllers)
