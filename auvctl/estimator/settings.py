"""Settings of the ``[estimator]`` section of a scenario (docs/scenario.md#estimator).

The covariances of the extended Kalman filter (`auvctl.estimator.ekf`) are given as standard
deviations per component (diagonal covariances), in the units of the state they belong to.
"""

from __future__ import annotations

from typing import Literal

from pydantic import PositiveInt

from auvctl.validation import NonNegativeVec6, PositiveVec6, StrictModel

#: measurement standard deviations the filter assumes when the scenario has no measurement
#: noise (exact sensors) and none are given: small against the S1 profile (docs/scenario.md), so the
#: estimate follows the measurement, and large enough to keep the update well conditioned;
#: also the floor under a measurement model's zero components (m, rad; m/s, rad/s)
EXACT_SENSOR_STD_ETA = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)
EXACT_SENSOR_STD_NU = (1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5)


class EstimatorSettings(StrictModel):
    """State estimator between the sensors and the controller (default: none).

    The extended Kalman filter's discrete process noise is added once per control step
    ``Ts`` (``P(k|k-1) = Phi P Phi^T + Q``), so its standard deviations are those of the
    change a state may make in one step beyond the model's prediction.
    """

    type: Literal["none", "ekf"] = "none"
    """``none``: the controller gets the measurement (the true state when the measurement
    model is off); ``ekf``: the extended Kalman filter of `auvctl.estimator.ekf`."""
    process_std_eta: NonNegativeVec6 = [1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5]
    """Process noise on ``eta`` per control step (m, m, m, rad, rad, rad): how far the
    kinematics ``eta' = J(eta) nu`` may be off in one step."""
    process_std_nu: NonNegativeVec6 = [2e-4, 2e-4, 2e-4, 1e-4, 1e-4, 1e-4]
    """Process noise on ``nu`` per control step (m/s x3, rad/s x3): unmodelled
    accelerations over one step (the wave force's fast part, model error)."""
    process_std_disturbance: NonNegativeVec6 = [0.5, 0.5, 0.5, 0.2, 0.2, 0.2]
    """Random-walk step of the generalized disturbance force per control step (N x3,
    N m x3): how fast current, buoyancy error and the wave bias may change. Larger tracks a
    changing disturbance faster and passes more sensor noise to the controller."""
    initial_std_disturbance: NonNegativeVec6 = [50.0, 50.0, 50.0, 20.0, 20.0, 20.0]
    """Standard deviation of the disturbance at ``k = 0``, where it is estimated as 0
    (N x3, N m x3)."""
    measurement_std_eta: PositiveVec6 | None = None
    """Standard deviation of the measured ``eta`` the filter assumes (m, m, m, rad, rad,
    rad). Default: the ``[measurement]`` model's ``noise_std_eta`` when it is enabled
    (components of 0 raised to `EXACT_SENSOR_STD_ETA`), else `EXACT_SENSOR_STD_ETA`;
    a value given here is used as given."""
    measurement_std_nu: PositiveVec6 | None = None
    """Standard deviation of the measured ``nu`` the filter assumes (m/s x3, rad/s x3);
    default as for `measurement_std_eta`, from ``noise_std_nu`` or `EXACT_SENSOR_STD_NU`."""
    substeps: PositiveInt = 10
    """RK4 sub-steps of the prediction per control step (one 0.1-s step diverges at
    start-up speeds, where the velocity dynamics have eigenvalues near -50 1/s)."""
