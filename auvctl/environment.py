"""Ocean disturbances: constant current and the second-order wave model (paper Section II-C).

Waves, eqs. (10)-(11), for each DoF ``i``::

    z1' = z2
    z2' = -omega_e^2 z1 - 2 xi omega_e z2 + K_w w(t)
    tau_w,i = z2 + d_i

``w`` is continuous white noise of intensity ``sigma^2``, integrated with the exact discrete
equivalent of the linear filter, so the statistics of ``z2`` do not depend on the step; its
stationary standard deviation is ``K_w sigma / sqrt(4 xi omega_e)``. The bias ``d_i`` is a
standard Wiener process clipped to ``[-d_max, d_max]``.

The scenario's ``[disturbance]`` settings (`DisturbanceSettings`) close the module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import NonNegativeFloat, PositiveFloat
from scipy.linalg import expm

from auvctl.kinematics import Array, rotation_zyx
from auvctl.validation import StrictModel, Vec3


@dataclass(frozen=True)
class WaveParameters:
    """Parameters of the wave model.

    Attributes
    ----------
    xi : float
        Damping ratio (-).
    omega_e : float
        Encounter frequency (rad/s).
    K_w : float
        Gain on the white noise (N s^0.5 per unit noise, N m for moments).
    sigma : float
        Standard deviation (intensity) of the white noise ``w``.
    d_max : float
        Bound of the Wiener bias (N, N m).
    independent : bool
        One signal for all six DoFs (False, the paper's case) or six independent ones.
    """

    xi: float = 0.2573
    omega_e: float = 0.8
    K_w: float = 1.5
    sigma: float = 0.15
    d_max: float = 100.0
    independent: bool = False

    @property
    def stationary_std(self) -> float:
        """Stationary standard deviation of the filter output ``z2``."""
        return self.K_w * self.sigma / np.sqrt(4.0 * self.xi * self.omega_e)


#: the paper's wave parameters (Section IV-A), the defaults of a scenario's
#: ``[disturbance.waves]``
PAPER_WAVES = WaveParameters()


def wave_transition(params: WaveParameters, h: float) -> tuple[Array, Array]:
    """Exact discretisation of the wave filter over a step ``h``.

    Uses Van Loan's method: ``z(t+h) = Phi z(t) + L n``, ``n ~ N(0, I_2)``, where
    ``L L^T`` is the covariance the white noise adds over ``h``.

    Parameters
    ----------
    params : WaveParameters
    h : float
        Step in s.

    Returns
    -------
    Phi : (2, 2) array
    L : (2, 2) array
        Lower-triangular factor of the added covariance.
    """
    w = params.omega_e
    A = np.array([[0.0, 1.0], [-(w**2), -2.0 * params.xi * w]])
    g = params.K_w * params.sigma
    Qc = np.array([[0.0, 0.0], [0.0, g * g]])
    van_loan = np.zeros((4, 4))
    van_loan[:2, :2] = -A
    van_loan[:2, 2:] = Qc
    van_loan[2:, 2:] = A.T
    E = expm(van_loan * h)
    Phi = E[2:, 2:].T
    Qd = Phi @ E[:2, 2:]
    Qd = 0.5 * (Qd + Qd.T)
    # Cholesky of a 2x2 PSD matrix, robust to a tiny negative rounding in the corner
    l11 = np.sqrt(max(Qd[0, 0], 0.0))
    l21 = Qd[1, 0] / l11 if l11 > 0 else 0.0
    l22 = np.sqrt(max(Qd[1, 1] - l21 * l21, 0.0))
    return Phi, np.array([[l11, 0.0], [l21, l22]])


class WaveModel:
    """Wave forces on all six DoFs, advanced in fixed steps from one random generator.

    Parameters
    ----------
    params : WaveParameters
    h : float
        Step the model is advanced by, in s (the simulator's sub-step).
    rng : numpy.random.Generator
        The run's single source of randomness.
    enabled : bool
        When False the force is zero and no random numbers are drawn.
    """

    def __init__(self, params: WaveParameters, h: float, rng: np.random.Generator, enabled=True):
        self.params = params
        self.h = float(h)
        self.rng = rng
        self.enabled = bool(enabled)
        self.n_signals = 6 if params.independent else 1
        self.Phi, self.L = wave_transition(params, self.h)
        self.z = np.zeros((2, self.n_signals))  # filter states, one column per signal
        self.d = np.zeros(self.n_signals)  # Wiener bias
        self._sqrt_h = np.sqrt(self.h)

    def force(self) -> Array:
        """Current wave force ``tau_w = z2 + d`` on the six DoFs (N, N m), shape (6,)."""
        if not self.enabled:
            return np.zeros(6)
        f = self.z[1] + self.d
        return np.broadcast_to(f, (6,)).copy() if self.n_signals == 1 else f.copy()

    def advance(self) -> None:
        """Advance the filter and the bias by one step ``h``."""
        if not self.enabled:
            return
        n = self.rng.standard_normal((3, self.n_signals))
        self.z = self.Phi @ self.z + self.L @ n[:2]
        d_max = self.params.d_max
        self.d = np.clip(self.d + self._sqrt_h * n[2], -d_max, d_max)

    def forces(self, steps: int) -> Array:
        """The forces of the next ``steps`` steps, advancing the model past them.

        Row ``s`` is `force` before the ``s``-th `advance`: the same numbers as ``steps``
        calls of both, from the same random numbers (one draw of ``(steps, 3, n)``
        normals is the same stream as ``steps`` draws of ``(3, n)``), in fewer numpy calls.

        Returns
        -------
        (steps, 6) array
            N, N m.
        """
        if not self.enabled:
            return np.zeros((steps, 6))
        normals = self.rng.standard_normal((steps, 3, self.n_signals))
        # L n of every step at once: numpy's stacked product is the same product per step
        noise = self.L @ normals[:, :2]
        Phi, z = self.Phi, self.z
        z2 = np.empty((steps, self.n_signals))
        for s in range(steps):
            z2[s] = z[1]
            z = Phi @ z + noise[s]
        # the bias: a left-to-right running sum is the step-by-step sum to the bit, while
        # it stays inside the clipping bounds; otherwise step by step
        d_max = self.params.d_max
        steps_d = self._sqrt_h * normals[:, 2]
        d = np.add.accumulate(np.vstack((self.d[None, :], steps_d)), axis=0)
        if np.any(np.abs(d) > d_max):
            d[0] = self.d
            for s in range(steps):
                d[s + 1] = np.clip(d[s] + steps_d[s], -d_max, d_max)
        self.z, self.d = z, d[-1].copy()
        return np.broadcast_to(z2 + d[:-1], (steps, 6)).copy()


def current_body(eta: Array, current_ned: Array) -> Array:
    """Body-frame current ``nu_c = [J1(eta)^T v_c; 0, 0, 0]`` (m/s), shape (6,).

    Parameters
    ----------
    eta : (6,) array
    current_ned : (3,) array
        Earth-frame current (m/s).
    """
    out = np.zeros(6)
    out[:3] = rotation_zyx(eta[3], eta[4], eta[5]).T @ current_ned
    return out


# --- the scenario's [disturbance] section: current and waves ---------------------------


class CurrentSettings(StrictModel):
    """Constant, irrotational ocean current."""

    enabled: bool = True
    velocity_ned: Vec3 = [0.2, 0.15, 0.1]
    """Earth-frame current ``v_c``, m/s."""


class WaveSettings(StrictModel):
    """Wave model, eqs. (10)-(11); the defaults are the paper's (`PAPER_WAVES`)."""

    enabled: bool = True
    independent: bool = PAPER_WAVES.independent
    """One signal for all six DoFs (the paper) or six independent signals."""
    xi: PositiveFloat = PAPER_WAVES.xi
    omega_e: PositiveFloat = PAPER_WAVES.omega_e
    """rad/s"""
    K_w: NonNegativeFloat = PAPER_WAVES.K_w
    sigma: NonNegativeFloat = PAPER_WAVES.sigma
    d_max: NonNegativeFloat = PAPER_WAVES.d_max
    """Bound of the Wiener bias, N and N m."""

    def parameters(self) -> WaveParameters:
        """The settings as the wave model takes them."""
        return WaveParameters(**self.model_dump(exclude={"enabled"}))


class DisturbanceSettings(StrictModel):
    """Ocean disturbances."""

    current: CurrentSettings = CurrentSettings()
    waves: WaveSettings = WaveSettings()
