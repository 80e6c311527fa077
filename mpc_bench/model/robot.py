"""Undercarriage data and kinematics of a pseudo-omnidirectional robot with steered wheels.

This module owns the robot: the :class:`Undercarriage` data (wheel positions, radii, the
steer/drive coupling, actuator limits; the ``cob3`` preset or a TOML file), the spherical form of
the twist (eq. 2), the inverse kinematics from the spherical state to per-wheel steering angles,
steering rates and drive-motor rates (eq. 3, 4), the forward kinematics from wheel states back to
the twist with its actuator-fighting residual (eq. 1), and the 2M singular points the MPC keeps
away from.  Angles are in rad, lengths in m, time in s; the robot frame has x forward, y left.

Wheel offset and steer/drive coupling: the convention of the robot's own controller, the
``cob_undercarriage_ctrl`` package of the Care-O-bot drivers, class ``UndercarriageCtrlGeom``
(the same formulas in every branch of ``cob_driver``, and in ``WheelData::updateState`` of the
later ``cob_omni_drive_controller``).  Wheel i has heading ``h = (cos b, sin b)`` for steering
angle ``b``; ``d = steer_offset``, ``r = wheel_radius``, ``c = steer_drive_coupling``.

- Wheel centre (``CalcExWheelPos``): ``c_i = p_i + d*(sin b, -cos b)``, i.e. ``d`` to the right of
  the heading.  Steering moves it relative to the body by ``d/db(...)*b_dot = +d*b_dot*h``, and the
  body's rotation moves the offset by ``omega x (c_i - p_i) = +omega*d*h``: both along the heading,
  so the steering angle that keeps the wheel free of side slip is still eq. (3) of the axis.
- Coupling: with the drive motor held, steering turns the wheel by ``c*b_dot``, so the wheel rolls
  at ``roll = motor + c*b_dot``.  Rolling without slip moves the wheel centre over the ground at
  ``r*roll`` along ``h``, which is the body point at ``c_i`` moving at ``w`` plus the steering part
  ``d*b_dot``.
- Hence (``InitUndercarriageCtrl``) ``dFactorVel = F = -c + d/r`` and the direct kinematics
  (``CalcDirect``): ``w = r*(motor - F*b_dot)``, the speed along ``h`` of the robot-fixed point at
  the wheel centre; the compensated drive command (``CalcControlStep``) is its exact inverse,
  ``motor = w/r + F*b_dot``.  For cob3, ``F = -0.5 + 0.022/0.075 = -0.2067``.  (The
  ``cob_omni_drive_controller`` version of ``calcControlStep`` adds ``F`` times the steering
  *angle* instead of its rate, which does not fit the units; the direct kinematics, identical in
  all versions, is followed.)
- Inverse kinematics (``CalcInverse``): the robot-fixed point at ``c_i`` has velocity
  ``v_i + omega*d*h`` (``v_i`` that of the steering axis, :meth:`Undercarriage.wheel_velocities`),
  so ``w = s*|v_i| + omega*d`` on the branch ``s = +-1`` (the wheel pointing along ``v_i`` or
  against it; flipping the branch also moves the wheel centre to the other side of the axis).
- Forward kinematics: ``w*h`` is the velocity of the body point at ``c_i(b)``; the twist is the
  least-squares rigid-body fit to those M velocities (eq. 1, written at the wheel centres rather
  than at the steering axes).  The robot's ``CalcDirect`` averages the wheel velocities and
  pairwise rotation estimates instead, an approximation of the same rigid-body relation.

The paper's geometry is kept where it states one: singular points are where the ICM lies on a
steering axis (the wheel centre then circles the axis at ``omega*d`` for any steering angle, so
the angle is undefined there as in eq. 3).  Steering alone (zero twist) gives ``w = 0``, i.e. the
compensated command ``motor = F*b_dot``, and never moves the robot.  A negative ``steer_offset``
puts the wheel centre on the left of the heading (the mirrored wheel module).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mpc_bench import inputs
from mpc_bench.errors import ConfigError

__all__ = [
    "PRESETS",
    "SPEED_EPS",
    "Undercarriage",
    "cob3",
    "load_undercarriage",
    "spherical_to_twist",
    "twist_to_spherical",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi

#: Below this steering-axis speed [m/s] a wheel's direction is undefined: it keeps its angle.
SPEED_EPS = 1e-9


def _scalar_or_array(a: np.ndarray):
    """Return a 0-d result as a numpy scalar (a ``float``), anything else unchanged."""
    return a[()] if a.ndim == 0 else a


def wrap_scalar(a: float) -> float:
    """:func:`wrap_angle` of one float, by the same IEEE operations on Python floats, so bit
    for bit the same number (NaN for a non-finite ``a``, as there).  A tenth of the array path's
    cost: the closed loop and every controller's ẋ_d wrap a few scalars each step, and numpy's
    0-d arrays made that tens of µs a step."""
    if not math.isfinite(a):
        return math.nan
    # the floor of a finite float is an integer a float holds exactly, so the product rounds
    # as numpy's float64 product does
    w = a + _TWO_PI * math.floor((math.pi - a) / _TWO_PI)
    if w > math.pi:
        w -= _TWO_PI
    if w <= -math.pi:
        w += _TWO_PI
    return w


def wrap_angle(a):
    """Wrap angles to (-pi, pi] (floor-based, broadcasting).

    Values already in (-pi, pi] are returned unchanged bit for bit; ``wrap_angle(-pi) == pi``.
    Unlike ``atan2(sin a, cos a)`` this involves no trigonometry and no rounding in range.
    A scalar goes through :func:`wrap_scalar` (the same number) and comes back as a numpy
    float, as a 0-d array's result does.
    """
    if isinstance(a, float | int | np.floating | np.integer):
        return np.float64(wrap_scalar(float(a)))
    a = np.asarray(a, dtype=float)
    w = a + _TWO_PI * np.floor((math.pi - a) / _TWO_PI)
    # Rounding in the floor division can land one period off at the interval ends.
    w = np.where(w > math.pi, w - _TWO_PI, w)
    w = np.where(w <= -math.pi, w + _TWO_PI, w)
    return _scalar_or_array(w)


def twist_to_spherical(vx, vy, omega, d_max):
    """Spherical twist (rho, phi, theta) of the robot twist (vx, vy, omega), eq. (2).

    ``rho = sqrt(vx^2 + vy^2 + (omega*d_max)^2)`` [m/s], ``phi = atan2(vy, vx)`` [rad] in
    (-pi, pi], ``theta = atan2(omega*d_max, sqrt(vx^2 + vy^2))`` [rad] in [-pi/2, pi/2].
    Broadcasting.  At ``rho == 0`` the angles are undefined and returned as 0 (the caller keeps
    its last ones); at ``theta = +-pi/2`` (pure rotation) ``phi`` is undefined.
    """
    vx, vy, omega = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (vx, vy, omega)))
    w = omega * d_max
    v_lin = np.hypot(vx, vy)
    rho = np.hypot(v_lin, w)
    moving = rho > 0.0
    # Explicit zeros at rest: atan2 of signed zeros would give +-pi.
    phi = np.where(moving, np.arctan2(vy, vx), 0.0)
    phi = np.where(phi == -math.pi, math.pi, phi)
    theta = np.where(moving, np.arctan2(w, v_lin), 0.0)
    return _scalar_or_array(rho), _scalar_or_array(phi), _scalar_or_array(theta)


def spherical_to_twist(rho, phi, theta, d_max):
    """Robot twist (vx [m/s], vy [m/s], omega [rad/s]) of a spherical twist; inverse of eq. (2)."""
    rho, phi, theta = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (rho, phi, theta)))
    v_lin = rho * np.cos(theta)
    vx = v_lin * np.cos(phi)
    vy = v_lin * np.sin(phi)
    omega = rho * np.sin(theta) / d_max
    return _scalar_or_array(vx), _scalar_or_array(vy), _scalar_or_array(omega)


_FLOAT_FIELDS = (
    "wheel_radius",
    "steer_offset",
    "steer_drive_coupling",
    "steer_rate_max",
    "steer_acc_max",
    "drive_rate_max",
    "drive_acc_max",
    "d_max",
)
_POSITIVE_FIELDS = frozenset(_FLOAT_FIELDS) - {"steer_offset", "steer_drive_coupling"}


#: the most wheel modules a robot may have (docs/simulation.md, "Limits"): the plant's period
#: and a run's trace grow linearly with M; Care-O-bot 3 has 4
MAX_WHEELS = 64


@dataclass(frozen=True)
class Undercarriage:
    """A pseudo-omnidirectional undercarriage with M >= 3 independently steered, driven wheels.

    Attributes:
        name: label of the robot (preset name or file stem).
        positions: (M, 2) steering-axis positions (x, y) [m] in the robot frame (x forward,
            y left), numbered from front-left counter-clockwise.  Stored as a read-only float copy.
        wheel_radius: drive wheel radius [m].
        steer_offset: distance from the steering axis to the wheel centre along the axle [m];
            positive: the wheel centre is to the right of the heading, as on the robot
            (``DistSteerAxisToDriveWheelCenter``; module docstring), negative: to the left.
        steer_drive_coupling: the wheel turns by ``coupling * steering motion`` when the drive
            motor is held [-] (``WheelNSteerDriveCoupling``).
        steer_rate_max: steering rate limit of a wheel module [rad/s].
        steer_acc_max: steering acceleration limit [rad/s^2].
        drive_rate_max: drive motor rate limit [rad/s].
        drive_acc_max: drive motor acceleration limit [rad/s^2].
        d_max: norming length of the spherical twist, eq. (2) [m].

    Invalid data raises :class:`~mpc_bench.errors.ConfigError`.  Equality compares values.
    """

    name: str
    positions: np.ndarray
    wheel_radius: float
    steer_offset: float
    steer_drive_coupling: float
    steer_rate_max: float
    steer_acc_max: float
    drive_rate_max: float
    drive_acc_max: float
    d_max: float

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"undercarriage name must be a non-empty string, got {self.name!r}")
        where = f"undercarriage {self.name!r}"
        try:
            pos = np.array(self.positions, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(
                f"{where}: positions must be a list of [x, y] pairs in m ({exc})"
            ) from None
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise ConfigError(
                f"{where}: positions must have shape (M, 2) (one [x, y] per wheel), "
                f"got shape {pos.shape}"
            )
        if pos.shape[0] < 3:
            raise ConfigError(
                f"{where}: need at least M = 3 wheels for a pseudo-omnidirectional undercarriage, "
                f"got M = {pos.shape[0]}; add steering-axis positions"
            )
        if pos.shape[0] > MAX_WHEELS:
            raise ConfigError(
                f"{where}: M = {pos.shape[0]} wheels, more than the {MAX_WHEELS} a robot may "
                "have (the plant's period and the trace grow with M; docs/simulation.md, "
                "'Limits'); give fewer steering-axis positions"
            )
        if not np.all(np.isfinite(pos)):
            raise ConfigError(f"{where}: positions must be finite numbers in m, got {pos.tolist()}")
        if np.ptp(pos, axis=0).max() == 0.0:
            raise ConfigError(
                f"{where}: all steering axes coincide, so the twist cannot be recovered from the "
                "wheels; give distinct positions"
            )
        pos.setflags(write=False)
        object.__setattr__(self, "positions", pos)
        for key in _FLOAT_FIELDS:
            raw = getattr(self, key)
            if isinstance(raw, bool) or not isinstance(raw, int | float | np.integer | np.floating):
                raise ConfigError(f"{where}: {key} must be a number, got {raw!r}")
            value = float(raw)
            if not math.isfinite(value):
                raise ConfigError(f"{where}: {key} must be finite, got {value}")
            if key in _POSITIVE_FIELDS and value <= 0.0:
                raise ConfigError(f"{where}: {key} must be > 0, got {value}; give a positive value")
            object.__setattr__(self, key, value)

    # -- value semantics (numpy arrays break the generated __eq__/__hash__) --------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Undercarriage):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def _key(self) -> tuple:
        return (self.name, self.positions.shape, self.positions.tobytes()) + tuple(
            getattr(self, k) for k in _FLOAT_FIELDS
        )

    @property
    def M(self) -> int:
        """Number of wheels."""
        return int(self.positions.shape[0])

    # -- data ----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict with exactly the keys :meth:`from_dict` accepts."""
        d: dict[str, Any] = {"name": self.name, "positions": self.positions.tolist()}
        d.update({k: float(getattr(self, k)) for k in _FLOAT_FIELDS})
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Undercarriage:
        """Build from a dict of the :meth:`to_dict` keys; an unknown or missing key is an error."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"undercarriage data must be a table/dict, got {type(d).__name__}")
        allowed = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(allowed))
        missing = [k for k in allowed if k not in d]
        if unknown:
            raise ConfigError(
                f"undercarriage data: unknown key(s) {', '.join(map(str, unknown))}; "
                f"allowed keys are {', '.join(allowed)}"
            )
        if missing:
            raise ConfigError(
                f"undercarriage data: missing key(s) {', '.join(missing)}; "
                f"every one of {', '.join(allowed)} is required"
            )
        return cls(**{k: d[k] for k in allowed})

    # -- cached geometry -----------------------------------------------------------------------
    @cached_property
    def _x_over_d(self) -> np.ndarray:
        return self.positions[:, 0] / self.d_max

    @cached_property
    def _y_over_d(self) -> np.ndarray:
        return self.positions[:, 1] / self.d_max

    # -- kinematics ----------------------------------------------------------------------------
    def singular_points(self) -> np.ndarray:
        """The 2M singular points (phi, theta) [rad]: the ICM lies on steering axis i.

        Rows 0..M-1 are for omega > 0, ``(atan2(-x_i, y_i), +atan(d_max/|p_i|))``; rows M..2M-1
        for omega < 0, ``(atan2(x_i, -y_i), -atan(d_max/|p_i|))``.  These are the centres of the
        paper's repulsive potentials (eq. 13).
        """
        x, y = self.positions[:, 0], self.positions[:, 1]
        theta = np.arctan2(self.d_max, np.hypot(x, y))
        pos = np.column_stack([np.arctan2(-x, y), theta])
        neg = np.column_stack([np.arctan2(x, -y), -theta])
        return np.vstack([pos, neg])

    def wheel_velocities(self, vx, vy, omega) -> np.ndarray:
        """Steering-axis velocities ``v_i = (vx - omega*y_i, vy + omega*x_i)`` [m/s].

        Broadcasting: inputs of shape S give shape S + (M, 2).
        """
        vx, vy, omega = (np.asarray(v, dtype=float)[..., None] for v in (vx, vy, omega))
        x, y = self.positions[:, 0], self.positions[:, 1]
        return np.stack(np.broadcast_arrays(vx - omega * y, vy + omega * x), axis=-1)

    def _unit_velocities(self, phi, theta):
        """Wheel velocities of the unit-rho twist and the trig terms, shape S + (M,)."""
        phi = np.asarray(phi, dtype=float)[..., None]
        theta = np.asarray(theta, dtype=float)[..., None]
        cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
        ux = ct * cp - st * self._y_over_d
        uy = ct * sp + st * self._x_over_d
        return ux, uy, cp, sp, ct, st

    def steering_angles(self, phi, theta) -> np.ndarray:
        """Steering angles ``beta_i = atan2(v_iy, v_ix)`` [rad] of the unit-rho twist, eq. (3).

        Independent of rho; each angle is meaningful modulo pi (the wheel may point either way,
        see :meth:`wheel_setpoints`) and undefined at the wheel's singular points.  Broadcasting:
        phi, theta of shape S give shape S + (M,).
        """
        ux, uy, *_ = self._unit_velocities(phi, theta)
        ux, uy = np.broadcast_arrays(ux, uy)
        return np.arctan2(uy, ux)

    def steering_rates(self, phi, theta, dphi, dtheta) -> np.ndarray:
        """Steering rates [rad/s], eq. (4): ``dbeta/dphi*dphi + dbeta/dtheta*dtheta``, analytic.

        With u_i the unit-twist wheel velocity, ``beta_dot = (u x u_dot)/|u|^2``.  Unbounded near
        a singular point, non-finite at it.  Broadcasting like :meth:`steering_angles`.
        """
        ux, uy, cp, sp, ct, st = self._unit_velocities(phi, theta)
        dphi = np.asarray(dphi, dtype=float)[..., None]
        dtheta = np.asarray(dtheta, dtype=float)[..., None]
        dux = -ct * sp * dphi - (st * cp + ct * self._y_over_d) * dtheta
        duy = ct * cp * dphi + (ct * self._x_over_d - st * sp) * dtheta
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = (ux * duy - uy * dux) / (ux * ux + uy * uy)
        return np.broadcast_to(rate, np.broadcast_shapes(ux.shape, dux.shape, duy.shape)).copy()

    @property
    def factor_vel(self) -> float:
        """Drive-rate compensation per unit steering rate [-]: ``-coupling + offset/radius``.

        The ``dFactorVel`` of the robot's controller (module docstring); -0.2067 for cob3.
        """
        return self.steer_offset / self.wheel_radius - self.steer_drive_coupling

    def wheel_centres(self, beta) -> np.ndarray:
        """Wheel-centre positions ``p_i + steer_offset*(sin beta_i, -cos beta_i)`` [m].

        Broadcasting: beta of shape S + (M,) gives shape S + (M, 2).
        """
        beta = np.asarray(beta, dtype=float)
        off = self.steer_offset
        cx = self.positions[:, 0] + off * np.sin(beta)
        cy = self.positions[:, 1] - off * np.cos(beta)
        return np.stack(np.broadcast_arrays(cx, cy), axis=-1)

    def motor_rate(self, speed, beta_dot) -> np.ndarray:
        """Compensated drive-motor rate [rad/s]: ``speed/wheel_radius + factor_vel*beta_dot``.

        ``speed`` [m/s] is the signed speed along the heading of the robot-fixed point at the
        wheel centre (module docstring); ``speed = 0`` with any ``beta_dot`` does not move the
        robot.  The inverse of :meth:`wheel_speed`.
        """
        speed = np.asarray(speed, dtype=float)
        beta_dot = np.asarray(beta_dot, dtype=float)
        return speed / self.wheel_radius + self.factor_vel * beta_dot

    def wheel_speed(self, motor_rate, beta_dot) -> np.ndarray:
        """Signed wheel speed along the heading [m/s]: ``wheel_radius*(motor - factor_vel*b_dot)``.

        The direct kinematics of the robot's controller (module docstring); the inverse of
        :meth:`motor_rate`.
        """
        motor_rate = np.asarray(motor_rate, dtype=float)
        beta_dot = np.asarray(beta_dot, dtype=float)
        return self.wheel_radius * (motor_rate - self.factor_vel * beta_dot)

    def wheel_setpoints(self, rho, phi, theta, dphi, dtheta, beta_current, drho=0.0):
        """Per-wheel set points (beta [rad], beta_dot [rad/s], drive_rate [rad/s]), eq. (3, 4).

        Each wheel takes the branch beta or beta + pi nearest (wrapped difference) to
        ``beta_current`` and drives backwards on the flipped branch; ``beta`` is returned
        unwrapped, ``beta_current + wrapped difference``.  A wheel whose steering axis hardly
        moves (``|v_i| < SPEED_EPS`` m/s, e.g. rho = 0 or at its singular point) keeps
        ``beta_current`` with ``beta_dot = 0``.  ``drive_rate`` is the signed drive *motor* rate,
        compensated for the steer/drive coupling and the wheel offset (module docstring): the
        wheel speed is the projection of v_i on the chosen heading, ``s*|v_i|`` for moving
        wheels, plus ``omega*steer_offset`` from the body's rotation carrying the offset wheel
        centre (non-zero at the wheel's own singular point, where the centre circles the axis).
        ``drho`` is accepted for eq. (4) but enters none of the returned values (beta does
        not depend on rho).  Broadcasting: rho, phi, ... of shape S and beta_current of shape
        S + (M,) (or (M,)) give shape S + (M,).
        """
        del drho  # beta_i does not depend on rho (eq. 3)
        rho = np.asarray(rho, dtype=float)[..., None]
        ux, uy, *_ = self._unit_velocities(phi, theta)
        beta_current = np.asarray(beta_current, dtype=float)
        moving = rho * np.hypot(ux, uy) >= SPEED_EPS
        diff = wrap_angle(np.arctan2(uy, ux) - beta_current)
        flip = np.abs(diff) > 0.5 * math.pi
        diff = np.where(flip, wrap_angle(diff + math.pi), diff)
        beta = beta_current + np.where(moving, diff, 0.0)
        rate = self.steering_rates(phi, theta, dphi, dtheta)
        beta_dot = np.where(moving, rate, 0.0)
        # omega*d_max = rho*sin(theta) (eq. 2), so omega*steer_offset needs no division
        spin = rho * np.sin(np.asarray(theta, dtype=float))[..., None] / self.d_max
        speed = rho * (ux * np.cos(beta) + uy * np.sin(beta)) + spin * self.steer_offset
        return beta, beta_dot, self.motor_rate(speed, beta_dot)

    def forward_kinematics(self, beta, motor_rate, beta_dot):
        """Least-squares twist of the wheel states, eq. (1) at the wheel centres, and its residual.

        Inverts :meth:`wheel_setpoints`: wheel i's robot-fixed wheel-centre point
        ``c_i = wheel_centres(beta)_i`` moves with ``u_i = wheel_speed(motor, beta_dot)_i * h_i``;
        the twist minimises ``sum_i |u_i - (vx - omega*c_iy, vy + omega*c_ix)|^2`` (normal
        equations, a 3x3 solve per sample since ``c_i`` depends on beta).  Returns ``(vx [m/s],
        vy [m/s], omega [rad/s], residual [m/s])``, the residual being the RMS over wheels of that
        misfit: how much the wheels fight each other.  Broadcasting: inputs of shape S + (M,)
        give outputs of shape S.
        """
        beta = np.asarray(beta, dtype=float)
        speed = self.wheel_speed(motor_rate, beta_dot)
        speed, beta = np.broadcast_arrays(speed, beta)
        u = np.stack([speed * np.cos(beta), speed * np.sin(beta)], axis=-1)
        c = self.wheel_centres(beta)
        cx, cy, ux, uy = c[..., 0], c[..., 1], u[..., 0], u[..., 1]
        sx, sy = cx.sum(-1), cy.sum(-1)
        n = np.full(sx.shape, float(self.M))
        zero = np.zeros(sx.shape)
        # A^T A and A^T u of the rows (1, 0, -c_iy), (0, 1, c_ix) of each wheel
        ata = np.stack(
            [
                np.stack([n, zero, -sy], axis=-1),
                np.stack([zero, n, sx], axis=-1),
                np.stack([-sy, sx, (cx * cx + cy * cy).sum(-1)], axis=-1),
            ],
            axis=-2,
        )
        atu = np.stack([ux.sum(-1), uy.sum(-1), (cx * uy - cy * ux).sum(-1)], axis=-1)
        twist = np.linalg.solve(ata, atu[..., None])[..., 0]
        vx, vy, omega = twist[..., 0], twist[..., 1], twist[..., 2]
        err_x = ux - (vx[..., None] - omega[..., None] * cy)
        err_y = uy - (vy[..., None] + omega[..., None] * cx)
        residual = np.sqrt(np.mean(err_x * err_x + err_y * err_y, axis=-1))
        return tuple(_scalar_or_array(np.asarray(q)) for q in (vx, vy, omega, residual))


def cob3() -> Undercarriage:
    """The Care-O-bot 3 undercarriage (docs/robot.md).

    Sources (public Care-O-bot 3 configuration):

    - steering-axis positions (+-0.235, +-0.185) m: ``cob_hardware_config/cob3-3/config/base/
      Platform.ini``; URDF ``caster_offset_x/y``;
    - wheel radius 0.075 m: ``Platform.ini`` ``RadiusWheel``;
    - steering axis to wheel centre 0.022 m: ``Platform.ini`` ``DistSteerAxisToDriveWheelCenter``;
    - steer/drive coupling 0.5: ``Platform.ini`` ``WheelNSteerDriveCoupling``;
    - steering rate / acceleration limits 10 rad/s, 40 rad/s^2: ``MotionCtrl.ini`` ``[SteerCtrl]``
      ``DPhiMax``, ``DDPhiMax``;
    - drive rate / acceleration limits 12.267 rad/s, 25.6 rad/s^2: ``Platform.ini``
      ``MaxDriveRate``; drive amplifier limits;
    - ``d_max`` = 0.29908 m = |p_i|: not published; this choice puts the singular points at
      theta = +-pi/4, matching the paper's Fig. 3.
    """
    return Undercarriage(
        name="cob3",
        positions=np.array([[0.235, 0.185], [-0.235, 0.185], [-0.235, -0.185], [0.235, -0.185]]),
        wheel_radius=0.075,
        steer_offset=0.022,
        steer_drive_coupling=0.5,
        steer_rate_max=10.0,
        steer_acc_max=40.0,
        drive_rate_max=12.267,
        drive_acc_max=25.6,
        d_max=0.29908,
    )


PRESETS: dict[str, Callable[[], Undercarriage]] = {"cob3": cob3}


def load_undercarriage(name_or_path: str | os.PathLike[str]) -> Undercarriage:
    """A preset by name (see :data:`PRESETS`), or a TOML file with the :meth:`~Undercarriage.
    from_dict` keys at top level (``positions = [[x, y], ...]`` in m)."""
    key = os.fspath(name_or_path)
    if key in PRESETS:
        return PRESETS[key]()
    presets = ", ".join(sorted(PRESETS))
    path = Path(key)
    if not path.exists():
        if path.suffix == ".toml" or os.sep in key or "/" in key:
            raise ConfigError(f"robot file {key!r} not found; give an existing TOML file path")
        raise ConfigError(
            f"unknown robot {key!r}; choose a preset ({presets}) or give the path to a TOML file"
        )
    # a regular file of bounded size and nesting, every decoding error one line (mpc_bench.inputs)
    data = inputs.load_toml(
        path, "robot file", inputs.MAX_TOML_BYTES, ConfigError, "give a robot TOML file"
    )
    try:
        return Undercarriage.from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"robot file {key!r}: {exc}") from None
