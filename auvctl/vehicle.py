"""The vehicle: rigid-body, added-mass, damping and restoring model (paper eq. (2), Appendix A).

The numbers live in a TOML data file (``auvctl/data/naminow_d.toml`` for the Naminow-D,
``auvctl/data/bluerov2_heavy.toml`` for the BlueROV2 Heavy); another vehicle is another
file. `load_vehicle` validates it and returns a `Vehicle` whose
methods give ``M``, ``C(nu)``, ``D(nu)``, ``g(eta)``, ``J(eta)`` in matrix form (the
definition the compiled code is tested against) and the plant's state derivative of
eq. (12) (the scalar equations of `auvctl.dynamics`, run on Python floats).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import Field, PositiveFloat, model_validator

from auvctl import dynamics
from auvctl.dynamics import VehicleData
from auvctl.errors import InputError, Problem
from auvctl.kinematics import Array, kinematics_matrix, skew
from auvctl.thrusters import Thrusters, ThrusterSpec, check_thrusters
from auvctl.validation import KeyedValueError, StrictModel, read_toml, validate

DATA_DIR = Path(__file__).parent / "data"
DEFAULT_VEHICLE = "naminow_d"

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class RigidBody(StrictModel):
    """Rigid-body parameters: mass (kg), weight and buoyancy (N), CG/CB (m), inertias (kg m^2)."""

    m: PositiveFloat
    W: PositiveFloat
    B: PositiveFloat
    r_g: Vec3
    r_b: Vec3
    I_xx: PositiveFloat
    I_yy: PositiveFloat
    I_zz: PositiveFloat


class AddedMass(StrictModel):
    """Added-mass derivatives in Fossen's notation (``X_udot`` = X due to udot)."""

    X_udot: float
    Y_vdot: float
    Z_wdot: float
    Y_rdot: float
    Z_qdot: float
    M_wdot: float
    N_vdot: float
    K_pdot: float
    M_qdot: float
    N_rdot: float


class Damping(StrictModel):
    """Quadratic damping derivatives (``X_uu`` = X_|u|u)."""

    X_uu: float
    Y_vv: float
    Z_ww: float
    K_pp: float
    M_qq: float
    N_rr: float
    Y_rr: float
    Z_qq: float
    M_ww: float
    N_vv: float


class LinearDamping(StrictModel):
    """Linear damping derivatives in Fossen's notation (``X_u`` = X due to u), Fossen's sign
    (negative on the diagonal); a missing key is 0."""

    X_u: float = 0.0
    Y_v: float = 0.0
    Z_w: float = 0.0
    K_p: float = 0.0
    M_q: float = 0.0
    N_r: float = 0.0
    Y_r: float = 0.0
    Z_q: float = 0.0
    M_w: float = 0.0
    N_v: float = 0.0

    @model_validator(mode="after")
    def _dissipative(self) -> LinearDamping:
        for key in ("X_u", "Y_v", "Z_w", "K_p", "M_q", "N_r"):
            if getattr(self, key) > 0:
                raise KeyedValueError(
                    key, "must be <= 0 (Fossen's sign: a positive diagonal derivative would "
                         "feed energy into the motion)")
        return self


class VehicleFile(StrictModel):
    """Schema of a vehicle data file."""

    name: str
    source: str = ""
    rigid_body: RigidBody
    added_mass: AddedMass
    damping: Damping
    #: none: no linear damping (the paper's model is quadratic only)
    linear_damping: LinearDamping | None = None
    #: none: the vehicle is driven by the six generalised forces within ``[limits]``
    thrusters: list[ThrusterSpec] = Field(default_factory=list)
    #: m, the radius of the hull sphere round the body origin that obstacle avoidance
    #: keeps clear (docs/obstacles.md); none: the vehicle cannot run among obstacles
    hull_radius: PositiveFloat | None = None

    @model_validator(mode="after")
    def _thruster_tables(self) -> VehicleFile:
        check_thrusters(self.thrusters)
        return self

    @model_validator(mode="after")
    def _mass_matrix_positive_definite(self) -> VehicleFile:
        M = mass_matrix(self)
        MA = added_mass(self.added_mass)
        if not np.allclose(MA, MA.T, rtol=0, atol=1e-9):
            raise KeyedValueError("added_mass", "the added-mass matrix M_A is not symmetric")
        eig = np.linalg.eigvalsh(M).min()
        if eig <= 0:
            # Name the table to look at. The added mass of an ideal fluid is positive
            # semi-definite; if M_A is, the rigid body is what M cannot carry (M_RB alone
            # need not be definite: the Naminow-D's is not, with I_yy < m x_g^2).
            ma_ok = np.linalg.eigvalsh(MA).min() >= 0
            key = "rigid_body" if ma_ok else "added_mass"
            hint = (
                "m, r_g and the inertias do not fit together (is r_g too far from the origin?)"
                if ma_ok
                else "M_A is not positive semi-definite (Fossen's sign: X_udot < 0)"
            )
            raise KeyedValueError(
                key,
                f"the mass matrix M = M_RB + M_A is not positive definite (smallest "
                f"eigenvalue {eig:.4g}): {hint}",
            )
        return self


def rigid_body_mass(rb: RigidBody) -> Array:
    """``M_RB = [[m I, -m S(r_g)], [m S(r_g), I_b]]`` (Appendix A), kg and kg m^2."""
    S = skew(np.asarray(rb.r_g, dtype=float))
    M = np.zeros((6, 6))
    M[:3, :3] = rb.m * np.eye(3)
    M[:3, 3:] = -rb.m * S
    M[3:, :3] = rb.m * S
    M[3:, 3:] = np.diag([rb.I_xx, rb.I_yy, rb.I_zz])
    return M


def _appendix_a_layout(diagonal: tuple[float, ...], Y_r: float, Z_q: float, M_w: float,
                       N_v: float) -> Array:
    """The sparsity both ``M_A`` and ``D_coef`` have in Appendix A: the six diagonal terms
    and the sway-yaw and heave-pitch couplings (row Y / column r, row Z / column q, ...)."""
    A = np.diag(np.asarray(diagonal, dtype=float))
    A[1, 5], A[2, 4], A[4, 2], A[5, 1] = Y_r, Z_q, M_w, N_v
    return A


def added_mass(am: AddedMass) -> Array:
    """``M_A = -[[X_udot ...]]`` laid out as in Appendix A (positive diagonal)."""
    diagonal = (am.X_udot, am.Y_vdot, am.Z_wdot, am.K_pdot, am.M_qdot, am.N_rdot)
    return -_appendix_a_layout(diagonal, am.Y_rdot, am.Z_qdot, am.M_wdot, am.N_vdot)


def damping_coefficients(d: Damping) -> Array:
    """``D_coef`` of Appendix A, so that the quadratic damping force is
    ``-D_coef (|nu| * nu)``."""
    diagonal = (d.X_uu, d.Y_vv, d.Z_ww, d.K_pp, d.M_qq, d.N_rr)
    return _appendix_a_layout(diagonal, d.Y_rr, d.Z_qq, d.M_ww, d.N_vv)


def linear_damping_coefficients(d: LinearDamping | None) -> Array:
    """``D_lin``, the linear damping derivatives laid out as ``D_coef`` (Fossen's sign), so
    that the linear damping force is ``-D_lin nu``; zeros without a ``[linear_damping]``."""
    if d is None:
        return np.zeros((6, 6))
    diagonal = (d.X_u, d.Y_v, d.Z_w, d.K_p, d.M_q, d.N_r)
    return _appendix_a_layout(diagonal, d.Y_r, d.Z_q, d.M_w, d.N_v)


def mass_matrix(spec: VehicleFile) -> Array:
    """``M = M_RB + M_A`` (kg, kg m, kg m^2)."""
    return rigid_body_mass(spec.rigid_body) + added_mass(spec.added_mass)


def coriolis_matrix_of(Mp: Array, nu: Array) -> Array:
    """Skew-symmetric Coriolis matrix of a 6x6 mass matrix (docs/conventions.md#plant).

    ``C(nu) = [[0, -S(M11 nu1 + M12 nu2)], [-S(M11 nu1 + M12 nu2), -S(M21 nu1 + M22 nu2)]]``.

    Parameters
    ----------
    Mp : (6, 6) array
    nu : (6,) array
        Body velocity ``[u, v, w, p, q, r]`` in m/s and rad/s.

    Returns
    -------
    (6, 6) array
    """
    a = Mp @ nu
    C = np.zeros((6, 6))
    S1 = skew(a[:3])
    C[:3, 3:] = -S1
    C[3:, :3] = -S1
    C[3:, 3:] = -skew(a[3:])
    return C


@dataclass(frozen=True)
class Vehicle:
    """A loaded, validated vehicle with the matrices of the model precomputed.

    Attributes
    ----------
    name : str
    spec : VehicleFile
        The validated file contents.
    M : (6, 6) array
        Mass matrix ``M_RB + M_A``.
    M_inv : (6, 6) array
    D_coef : (6, 6) array
        Quadratic damping coefficients (negative numbers, Fossen's sign).
    D_lin : (6, 6) array
        Linear damping coefficients (negative numbers, Fossen's sign); zeros for a file
        without ``[linear_damping]``.
    data : VehicleData
        The same numbers laid out for `auvctl.dynamics` (arrays and Python lists), derived
        from the fields above at construction, so `dataclasses.replace` recomputes it.
    thrusters : Thrusters or None
        The ``[[thrusters]]`` of the file and their allocation ``tau = T F``; None: the
        vehicle is driven by ``tau`` directly (the paper's).
    """

    name: str
    spec: VehicleFile
    M: Array = field(repr=False)
    M_inv: Array = field(repr=False)
    D_coef: Array = field(repr=False)
    D_lin: Array = field(default_factory=lambda: np.zeros((6, 6)), repr=False)
    #: the numbers laid out for `auvctl.dynamics` (its arrays and lists), never passed in
    data: VehicleData = field(init=False, repr=False, compare=False)
    thrusters: Thrusters | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rb = self.spec.rigid_body
        object.__setattr__(self, "thrusters", Thrusters.from_specs(self.spec.thrusters)
                           if self.spec.thrusters else None)
        # frozen: the derived field is set past the dataclass's __setattr__
        object.__setattr__(self, "data", VehicleData(self.M, self.M_inv, self.D_coef,
                                                     rb.W, rb.B, rb.r_g, rb.r_b, self.D_lin))

    @classmethod
    def from_spec(cls, spec: VehicleFile) -> Vehicle:
        """Build from a validated `VehicleFile`."""
        M = mass_matrix(spec)
        M_inv = np.linalg.inv(M)
        D = damping_coefficients(spec.damping)
        return cls(
            name=spec.name,
            spec=spec,
            M=M,
            M_inv=M_inv,
            D_coef=D,
            D_lin=linear_damping_coefficients(spec.linear_damping),
        )

    # --- model pieces (Appendix A) ---------------------------------------------------
    def coriolis(self, nu: Array) -> Array:
        """``C(nu) = C_RB(nu) + C_A(nu)`` (6x6), skew-symmetric."""
        return coriolis_matrix_of(self.M, nu)

    def damping(self, nu: Array) -> Array:
        """``D(nu) = -D_lin - D_coef diag(|nu|)`` (6x6), so ``-D(nu) nu`` is the damping
        force (Fossen's ``D_l + D_q(|nu|)``); ``-D_coef diag(|nu|)`` alone for a vehicle
        without linear damping."""
        D = -self.D_coef * np.abs(nu)[None, :]
        if self.D_lin.any():  # a zero D_lin is not added: it could turn a -0.0 into 0.0
            D = D - self.D_lin
        return D

    def restoring(self, eta: Array) -> Array:
        """``g(eta)``, weight and buoyancy forces and moments (N, N m), Appendix A.

        The roll row is Fossen's (Handbook of Marine Craft Hydrodynamics, eq. (4.6)),
        ``-g_y cos(theta) cos(phi) + g_z cos(theta) sin(phi)``, not the appendix's, which
        swaps ``sin(phi)`` and ``cos(phi)`` (a typo in the paper: its row gives the roll
        moment ``g_z`` at ``phi = theta = 0``, where an upright vehicle has none). The
        other five rows are the appendix's."""
        rb = self.spec.rigid_body
        W, B = rb.W, rb.B
        gx = rb.r_g[0] * W - rb.r_b[0] * B
        gy = rb.r_g[1] * W - rb.r_b[1] * B
        gz = rb.r_g[2] * W - rb.r_b[2] * B
        phi, theta = eta[3], eta[4]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        return np.array(
            [
                (W - B) * st,
                -(W - B) * ct * sf,
                -(W - B) * ct * cf,
                -gy * ct * cf + gz * ct * sf,
                gz * st + gx * ct * cf,
                -gx * ct * sf - gy * st,
            ]
        )

    def kinematics(self, eta: Array) -> Array:
        """``J(eta)`` (6x6)."""
        return kinematics_matrix(eta)

    # --- plant, eq. (12) ---------------------------------------------------------------
    def state_derivative(
        self,
        x: Array,
        tau: Array,
        tau_wave: Array | None = None,
        current_ned: Array | None = None,
        *,
        restoring: bool = True,
        damping: bool = True,
    ) -> Array:
        """Plant state derivative ``x' = f(x, tau, tau_w, v_c)`` of eq. (12).

        ``eta' = J(eta) nu`` and
        ``M nu' + C(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau + tau_w``,
        with ``nu_r = nu - [J1(eta)^T v_c; 0]``.

        Parameters
        ----------
        x : (12,) array
            State ``[eta; nu]`` (m, rad, m/s, rad/s).
        tau : (6,) array
            Thruster forces and moments (N, N m).
        tau_wave : (6,) array, optional
            Wave forces and moments (N, N m); zero when omitted.
        current_ned : (3,) array, optional
            Earth-frame ocean current ``v_c`` (m/s); zero when omitted.
        restoring, damping : bool
            Switch ``g(eta)`` or ``D(nu)`` off (for tests of invariants).

        Returns
        -------
        (12,) array
        """
        # `auvctl.dynamics` on Python floats: this runs 40 times per control step, and on
        # 6-vectors plain floats are several times faster than numpy calls
        out = np.empty(12)
        tw = _ZERO6 if tau_wave is None else tau_wave.tolist()
        vc = _ZERO3 if current_ned is None else [float(c) for c in current_ned[:3]]
        dynamics.state_derivative(x.tolist(), tau.tolist(), tw, *self.data.python,
                                  vc, current_ned is not None, restoring, damping,
                                  [[0.0] * 6, [0.0] * 6, [0.0] * 6], out)
        return out


_ZERO3, _ZERO6 = [0.0] * 3, [0.0] * 6


def vehicle_path(name_or_path: str | Path) -> Path:
    """Resolve a vehicle name (``naminow_d``) or a path to a vehicle TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return DATA_DIR / f"{name_or_path}.toml"


def load_vehicle(name_or_path: str | Path = DEFAULT_VEHICLE) -> Vehicle:
    """Load and validate a vehicle data file.

    Parameters
    ----------
    name_or_path : str or Path
        A shipped vehicle's name (``"naminow_d"``) or a path to a TOML file.

    Returns
    -------
    Vehicle

    Raises
    ------
    InputError
        Missing file, TOML syntax error, missing or unknown key, non-finite or
        non-positive value, or a mass matrix that is not positive definite.
    """
    path = vehicle_path(name_or_path)
    if not path.exists():
        raise InputError(str(path), [Problem("", "vehicle file not found")])
    spec = validate(VehicleFile, read_toml(path), str(path))
    return Vehicle.from_spec(spec)


#: What each multiplier of `scale_vehicle` touches in the vehicle file (one source for the
#: code, the docs and the tests): ``multiplier -> ((table, keys), ...)``; a table the file
#: does not have (an absent ``[linear_damping]``) is left absent.
SCALED_KEYS: dict[str, tuple[tuple[str, tuple[str, ...]], ...]] = {
    # mass and weight together: W = m g holds for the plant as for the file, so a heavier
    # plant also sinks more (W - B changes); scale buoyancy to compensate
    "mass": (("rigid_body", ("m", "W")),),
    "inertia": (("rigid_body", ("I_xx", "I_yy", "I_zz")),),
    "added_mass": (("added_mass", tuple(AddedMass.model_fields)),),
    # all of D(nu): the quadratic derivatives and the linear ones
    "damping": (("damping", tuple(Damping.model_fields)),
                ("linear_damping", tuple(LinearDamping.model_fields))),
    "buoyancy": (("rigid_body", ("B",)),),
}


def scale_vehicle(vehicle: Vehicle, scales: dict[str, float], source: str = "") -> Vehicle:
    """A vehicle whose parameters are those of ``vehicle`` times multipliers.

    Each multiplier scales the vehicle-file keys listed in `SCALED_KEYS`: ``mass`` the
    mass ``m`` and the weight ``W`` (so ``W = m g`` still holds and ``M_RB``'s mass terms
    ``m``, ``m S(r_g)`` scale), ``inertia`` ``I_xx, I_yy, I_zz``, ``added_mass`` every
    added-mass derivative (the whole ``M_A``), ``damping`` every quadratic and every linear
    damping derivative (the whole ``D_coef`` and ``D_lin``, so all of ``D(nu)``; a file
    without ``[linear_damping]`` stays without), ``buoyancy`` ``B`` alone. ``r_g`` and
    ``r_b`` are kept. The result is validated as a vehicle file is (``M`` positive
    definite).

    Parameters
    ----------
    vehicle : Vehicle
    scales : dict of str to float
        Multipliers by name (keys of `SCALED_KEYS`; a missing one is 1), dimensionless.
    source : str
        Names the scaled vehicle in messages.

    Returns
    -------
    Vehicle
        ``vehicle`` itself when every multiplier is 1.

    Raises
    ------
    InputError
        The scaled vehicle is not valid; the problem's key is the vehicle-file table
        (``rigid_body`` or ``added_mass``).
    """
    unknown = set(scales) - set(SCALED_KEYS)
    if unknown:
        raise ValueError(f"unknown vehicle scales {sorted(unknown)}")
    if all(float(v) == 1.0 for v in scales.values()):
        return vehicle
    data = vehicle.spec.model_dump()
    for name, factor in scales.items():
        for section, keys in SCALED_KEYS[name]:
            if data.get(section) is None:
                continue
            for key in keys:
                data[section][key] = data[section][key] * float(factor)
    spec = validate(VehicleFile, data, source or f"{vehicle.name} (scaled)")
    return Vehicle.from_spec(spec)
