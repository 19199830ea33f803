"""The vehicle's sensors: what the controller (or the estimator) is given instead of the
plant's true state (``[measurement]``, docs/scenario.md).

A full-state measurement with white Gaussian noise and a constant bias::

    z(k) = x(k) + b + diag(sigma) n(k),   n(k) ~ N(0, I_12)

``x = [eta; nu]``. The noise comes from a generator of its own, the stream
`MEASUREMENT_STREAM` of the run's seed, so that switching the sensors on changes nothing
else in the run (the waves draw from the root stream, ``default_rng(seed)``).

The scenario's ``[measurement]`` settings (`MeasurementSettings`) close the module.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import NonNegativeFloat, model_validator

from auvctl.kinematics import Array
from auvctl.validation import KeyedValueError, NonNegativeVec6, StrictModel, Vec6

#: Reference sensor profiles, noise standard deviations ``(eta, nu)``: m, m, m, rad, rad,
#: rad and m/s x3, rad/s x3. "S1": position 2/2/1 cm, attitude 0.2 deg,
#: velocity 0.5 cm/s, rates ~0.1 deg/s.
SENSOR_PROFILES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "S1": ((0.02, 0.02, 0.01, 0.0035, 0.0035, 0.0035),
           (0.005, 0.005, 0.005, 0.002, 0.002, 0.002)),
}

#: Spawn key of the measurement noise's stream under ``SeedSequence(simulation.seed)``.
MEASUREMENT_STREAM = 1


def measurement_rng(seed: int) -> np.random.Generator:
    """The measurement noise's generator: a child of the run's seed, independent of the
    root stream ``default_rng(seed)`` the waves draw from.

    Parameters
    ----------
    seed : int
        ``simulation.seed``.
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(MEASUREMENT_STREAM,)))


class MeasurementModel:
    """Full-state sensor with white Gaussian noise and a constant bias.

    Parameters
    ----------
    noise_std : (12,) array
        Standard deviation per component of ``[eta; nu]``: m, m, m, rad, rad, rad, m/s x3,
        rad/s x3.
    bias : (12,) array
        Constant offset per component, same units.
    rng : numpy.random.Generator
        The sensors' own generator (`measurement_rng`).
    """

    def __init__(self, noise_std: Array, bias: Array, rng: np.random.Generator):
        self.noise_std = np.asarray(noise_std, dtype=float).reshape(12)
        self.bias = np.asarray(bias, dtype=float).reshape(12)
        self.rng = rng

    def measure(self, x: Array) -> Array:
        """The measurement ``z(k)`` of the true state ``x(k)`` (12,); draws 12 normals.

        Parameters
        ----------
        x : (12,) array
            True ``[eta; nu]``, m, rad, m/s, rad/s.
        """
        return x + self.bias + self.noise_std * self.rng.standard_normal(12)


# --- the scenario's [measurement] section ----------------------------------------------


class MeasurementSettings(StrictModel):
    """Sensors between the plant and the controller (default off: the controller gets the
    true state). ``z = x + bias + noise_scale * noise_std * n``, ``n`` white, N(0, I)."""

    enabled: bool = False
    profile: Literal["S1"] | None = None
    """A reference sensor profile for the noise (`auvctl.sensors.SENSOR_PROFILES`), instead
    of ``noise_std_eta`` and ``noise_std_nu``."""
    noise_scale: NonNegativeFloat = 1.0
    """Multiplies the noise standard deviations (the profile's or the given ones), e.g.
    0.5 or 2 for half or twice S1. The bias is not scaled."""
    noise_std_eta: NonNegativeVec6 | None = None
    """Noise standard deviation of ``eta``, m, m, m, rad, rad, rad (default: none)."""
    noise_std_nu: NonNegativeVec6 | None = None
    """Noise standard deviation of ``nu``, m/s x3, rad/s x3 (default: none)."""
    bias_eta: Vec6 = [0.0] * 6
    """Constant bias of the measured ``eta``, m and rad."""
    bias_nu: Vec6 = [0.0] * 6
    """Constant bias of the measured ``nu``, m/s and rad/s."""

    @model_validator(mode="after")
    def _profile_or_values(self) -> MeasurementSettings:
        if self.profile is not None:
            for key in ("noise_std_eta", "noise_std_nu"):
                if getattr(self, key) is not None:
                    raise KeyedValueError(key, f"give either profile = {self.profile!r} or "
                                               "noise_std_eta / noise_std_nu, not both")
        return self

    def noise_std(self) -> np.ndarray:
        """Standard deviation per component of ``[eta; nu]`` (12,), with ``noise_scale``."""
        if self.profile is not None:
            eta, nu = SENSOR_PROFILES[self.profile]
        else:
            eta = self.noise_std_eta or [0.0] * 6
            nu = self.noise_std_nu or [0.0] * 6
        return self.noise_scale * np.concatenate((eta, nu)).astype(float)

    def bias(self) -> np.ndarray:
        """Constant bias per component of ``[eta; nu]`` (12,)."""
        return np.concatenate((self.bias_eta, self.bias_nu)).astype(float)
