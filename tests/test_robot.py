"""Tests of mpc_bench.model.robot: spherical twist, wheel IK/FK, singular points, robot data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mpc_bench.errors import ConfigError
from mpc_bench.model.robot import (
    PRESETS,
    Undercarriage,
    cob3,
    load_undercarriage,
    spherical_to_twist,
    twist_to_spherical,
    wrap_angle,
    wrap_scalar,
)

ROBOT = cob3()
ATOL = 1e-9  # round trips that are exact up to rounding

speeds = st.floats(-2.0, 2.0, allow_nan=False)
rates = st.floats(-5.0, 5.0, allow_nan=False)
angles = st.floats(-math.pi, math.pi, allow_nan=False)
thetas = st.floats(-1.5, 1.5, allow_nan=False)
any_angles = st.floats(-50.0, 50.0, allow_nan=False)


def three_wheeler() -> Undercarriage:
    ang = np.deg2rad([60.0, 180.0, 300.0])
    data = ROBOT.to_dict() | {
        "name": "tri",
        "positions": (0.3 * np.column_stack([np.cos(ang), np.sin(ang)])).tolist(),
        "d_max": 0.3,
    }
    return Undercarriage.from_dict(data)


def min_unit_speed(robot: Undercarriage, phi: float, theta: float) -> float:
    """Smallest steering-axis speed of the unit-rho twist: distance from a singular point."""
    vx, vy, om = spherical_to_twist(1.0, phi, theta, robot.d_max)
    return float(np.linalg.norm(robot.wheel_velocities(vx, vy, om), axis=-1).min())


# -- angles and the spherical twist ---------------------------------------------------------------


@given(any_angles)
def test_wrap_angle_range_and_congruence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9


@given(st.floats(-math.pi, math.pi, allow_nan=False).filter(lambda a: a > -math.pi))
def test_wrap_angle_identity_in_range(a):
    assert wrap_angle(a) == a


def _array_wrap(a: np.ndarray) -> np.ndarray:
    """wrap_angle's array path (a 1-d array never takes the scalar one)."""
    return wrap_angle(np.asarray(a, dtype=float))


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_wrap_scalar_is_the_array_path_bit_for_bit(a):
    with np.errstate(invalid="ignore"):
        ref = _array_wrap(np.array([a]))[0]
    got = wrap_scalar(a)
    assert type(got) is float
    if math.isnan(ref):
        assert math.isnan(got)
    else:
        assert got == ref and math.copysign(1.0, got) == math.copysign(1.0, ref)


def test_wrap_scalar_at_the_interval_ends_and_far_out():
    """The values where the floor division rounds one period off, and huge ones."""
    pi, two_pi = math.pi, 2.0 * math.pi
    ends = [
        pi,
        -pi,
        np.nextafter(pi, 0.0),
        np.nextafter(-pi, 0.0),
        np.nextafter(pi, 4.0),
        np.nextafter(-pi, -4.0),
        3 * pi,
        -3 * pi,
        1e3 * two_pi + pi,
        -1e3 * two_pi - pi,
        1e15,
        -1e15,
        2.0**53,
        1e300,
        -1e300,
        5e-324,
        -0.0,
        0.0,
    ]
    a = np.array(ends, dtype=float)
    a = np.concatenate([a, np.nextafter(a, np.inf), np.nextafter(a, -np.inf)])
    ref = _array_wrap(a)
    got = np.array([wrap_scalar(float(v)) for v in a])
    assert np.array_equal(np.signbit(got), np.signbit(ref))
    assert np.array_equal(got, ref)


def test_wrap_angle_of_a_scalar_is_a_numpy_float_as_before():
    for a in (7.0, np.float64(-7.0), 3, np.int64(-4), np.float32(2.5)):
        w = wrap_angle(a)
        assert isinstance(w, np.float64)
        assert w == _array_wrap(np.array([float(a)]))[0]
    assert isinstance(wrap_angle(np.array(7.0)), np.float64)  # a 0-d array: the array path
    assert np.isnan(wrap_angle(math.inf)) and np.isnan(wrap_angle(math.nan))


def test_wrap_angle_ends_and_broadcast():
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    out = wrap_angle(np.array([[0.0, 7.0], [-7.0, 4 * math.pi]]))
    assert out.shape == (2, 2)
    np.testing.assert_allclose(
        out, [[0.0, 7.0 - 2 * math.pi], [2 * math.pi - 7.0, 0.0]], atol=1e-12
    )


@given(speeds, speeds, rates)
def test_twist_spherical_round_trip(vx, vy, om):
    rho, phi, theta = twist_to_spherical(vx, vy, om, ROBOT.d_max)
    assert rho >= 0.0
    assert -math.pi / 2 <= theta <= math.pi / 2
    assert -math.pi < phi <= math.pi
    back = spherical_to_twist(rho, phi, theta, ROBOT.d_max)
    np.testing.assert_allclose(back, (vx, vy, om), atol=ATOL)


@given(st.floats(1e-3, 3.0), angles.filter(lambda a: a > -math.pi), thetas)
def test_spherical_twist_round_trip(rho, phi, theta):
    twist = spherical_to_twist(rho, phi, theta, ROBOT.d_max)
    r2, p2, t2 = twist_to_spherical(*twist, ROBOT.d_max)
    assert r2 == pytest.approx(rho, rel=1e-12)
    assert t2 == pytest.approx(theta, abs=1e-9)
    assert abs(wrap_angle(p2 - phi)) < 1e-9


def test_spherical_at_rest_and_pure_rotation():
    assert twist_to_spherical(0.0, 0.0, 0.0, 0.3) == (0.0, 0.0, 0.0)
    assert twist_to_spherical(-0.0, -0.0, 0.0, 0.3) == (0.0, 0.0, 0.0)
    _, _, theta = twist_to_spherical(0.0, 0.0, -1.0, 0.3)
    assert theta == pytest.approx(-math.pi / 2)
    rho, phi, theta = twist_to_spherical(np.zeros(3), np.ones(3), np.zeros(3), 0.3)
    assert rho.shape == phi.shape == theta.shape == (3,)


@given(st.floats(1e-3, 3.0), st.floats(1e-3, 3.0), angles, thetas)
def test_steering_angles_independent_of_rho(rho1, rho2, phi, theta):
    assume(min_unit_speed(ROBOT, phi, theta) > 1e-3)
    angles_ = []
    for rho in (rho1, rho2):
        v = ROBOT.wheel_velocities(*spherical_to_twist(rho, phi, theta, ROBOT.d_max))
        angles_.append(np.arctan2(v[:, 1], v[:, 0]))
        np.testing.assert_allclose(
            wrap_angle(angles_[-1] - ROBOT.steering_angles(phi, theta)), 0.0, atol=1e-9
        )
    np.testing.assert_allclose(wrap_angle(angles_[0] - angles_[1]), 0.0, atol=1e-9)


def test_steering_angles_broadcast():
    phi = np.linspace(-3, 3, 12).reshape(3, 4)
    theta = np.linspace(-1, 1, 4)
    out = ROBOT.steering_angles(phi, theta)
    assert out.shape == (3, 4, ROBOT.M)
    np.testing.assert_array_equal(out[2, 1], ROBOT.steering_angles(phi[2, 1], theta[1]))
    rates_ = ROBOT.steering_rates(phi, theta, 0.5, -0.2)
    assert rates_.shape == (3, 4, ROBOT.M)
    np.testing.assert_allclose(rates_[1, 3], ROBOT.steering_rates(phi[1, 3], theta[3], 0.5, -0.2))


def test_wheel_velocities_formula():
    v = ROBOT.wheel_velocities(0.2, -0.1, 0.5)
    assert v.shape == (4, 2)
    x, y = ROBOT.positions.T
    np.testing.assert_allclose(v, np.column_stack([0.2 - 0.5 * y, -0.1 + 0.5 * x]))
    assert ROBOT.wheel_velocities(np.zeros(5), 0.0, 0.0).shape == (5, 4, 2)


# -- singular points ------------------------------------------------------------------------------


def test_cob3_singular_points():
    sp = ROBOT.singular_points()
    assert sp.shape == (2 * ROBOT.M, 2)
    np.testing.assert_allclose(np.sort(np.abs(sp[:, 0])), [0.9039] * 4 + [2.2377] * 4, atol=1e-4)
    np.testing.assert_allclose(sp[:4, 1], math.pi / 4, atol=1e-4)
    np.testing.assert_allclose(sp[4:, 1], -math.pi / 4, atol=1e-4)
    # W1 is front-left: at omega > 0 its singular direction points to the right-front.
    assert sp[0, 0] == pytest.approx(-0.9039, abs=1e-4)
    assert sp[ROBOT.M, 0] == pytest.approx(2.2377, abs=1e-4)


@pytest.mark.parametrize("robot", [ROBOT, three_wheeler()], ids=["cob3", "tri"])
def test_wheel_stops_at_its_singular_point(robot):
    sp = robot.singular_points()
    for row, (phi, theta) in enumerate(sp):
        speed = np.linalg.norm(
            robot.wheel_velocities(*spherical_to_twist(1.0, phi, theta, robot.d_max)), axis=-1
        )
        i = row % robot.M
        assert speed[i] < 1e-12
        assert np.delete(speed, i).min() > 0.1


# -- steering rates, eq. (4) ----------------------------------------------------------------------


@settings(max_examples=200)
@given(angles, thetas, rates, rates)
def test_steering_rates_match_finite_differences(phi, theta, dphi, dtheta):
    assume(min_unit_speed(ROBOT, phi, theta) > 0.1)
    h = 1e-6
    plus = ROBOT.steering_angles(phi + h * dphi, theta + h * dtheta)
    minus = ROBOT.steering_angles(phi - h * dphi, theta - h * dtheta)
    fd = wrap_angle(plus - minus) / (2 * h)
    np.testing.assert_allclose(ROBOT.steering_rates(phi, theta, dphi, dtheta), fd, atol=1e-5)


def test_steering_rate_grows_near_singular_point():
    phi0, theta0 = ROBOT.singular_points()[0]
    mags = [
        abs(ROBOT.steering_rates(phi0, theta0 + eps, 1.0, 0.0)[0]) for eps in (1e-1, 1e-2, 1e-3)
    ]
    assert mags[0] < mags[1] < mags[2]
    assert mags[2] > 50 * mags[0]
    # Other wheels stay moderate.
    assert np.abs(ROBOT.steering_rates(phi0, theta0 + 1e-3, 1.0, 0.0)[1:]).max() < 5.0


# -- wheel set points -----------------------------------------------------------------------------


def test_wheel_setpoints_nearest_branch_flips_drive():
    phi, theta, rho = 0.4, 0.2, 0.5
    raw = ROBOT.steering_angles(phi, theta)
    speed = rho * np.linalg.norm(
        ROBOT.wheel_velocities(*spherical_to_twist(1.0, phi, theta, ROBOT.d_max)), axis=-1
    )
    # the offset wheel centre is carried round at omega*steer_offset along the heading, on
    # either branch (flipping the wheel also moves its centre to the other side of the axis)
    spin = rho * math.sin(theta) / ROBOT.d_max * ROBOT.steer_offset
    beta, beta_dot, drive = ROBOT.wheel_setpoints(rho, phi, theta, 0.0, 0.0, raw - 0.1)
    np.testing.assert_allclose(beta, raw, atol=1e-12)
    np.testing.assert_allclose(beta_dot, 0.0)
    np.testing.assert_allclose(drive, (speed + spin) / ROBOT.wheel_radius, rtol=1e-12)

    current = raw + math.pi + 0.1
    beta, _, drive = ROBOT.wheel_setpoints(rho, phi, theta, 0.0, 0.0, current)
    np.testing.assert_allclose(beta, raw + math.pi, atol=1e-12)
    np.testing.assert_allclose(drive, (-speed + spin) / ROBOT.wheel_radius, rtol=1e-12)

    # Unwrapped: several turns away, beta stays next to the current angle.
    current = raw + 10 * math.pi + 0.05
    beta, _, drive = ROBOT.wheel_setpoints(rho, phi, theta, 0.0, 0.0, current)
    np.testing.assert_allclose(beta, current - 0.05, atol=1e-9)
    assert np.all(drive > 0)


@given(angles, thetas, rates, rates, st.lists(any_angles, min_size=4, max_size=4))
def test_wheel_setpoints_within_quarter_turn(phi, theta, dphi, dtheta, current):
    assume(min_unit_speed(ROBOT, phi, theta) > 1e-3)
    current = np.array(current)
    beta, beta_dot, _ = ROBOT.wheel_setpoints(0.7, phi, theta, dphi, dtheta, current)
    assert np.all(np.abs(beta - current) <= math.pi / 2 + 1e-12)
    # beta is congruent to the raw angle modulo pi, and rates are branch independent.
    d = np.mod(beta - ROBOT.steering_angles(phi, theta) + 0.5, math.pi) - 0.5
    np.testing.assert_allclose(d, 0.0, atol=1e-9)
    np.testing.assert_allclose(beta_dot, ROBOT.steering_rates(phi, theta, dphi, dtheta))


def test_wheel_setpoints_continuous_along_path():
    # phi sweeps through the +-pi wrap, theta changes sign: no singular point on the path.
    t = np.linspace(0.0, 1.0, 401)
    phi = wrap_angle(2.0 + 2.5 * t)
    theta = 0.3 - 0.6 * t
    beta = ROBOT.steering_angles(phi[0], theta[0])
    drives, betas = [], []
    for p, th in zip(phi, theta, strict=True):
        beta, _, drive = ROBOT.wheel_setpoints(0.5, p, th, 0.0, 0.0, beta)
        betas.append(beta)
        drives.append(drive)
    assert np.abs(np.diff(betas, axis=0)).max() < 0.05
    assert np.abs(np.diff(drives, axis=0)).max() < 0.1


def test_wheel_setpoints_still_wheels_keep_angle():
    current = np.array([0.3, -1.0, 2.0, 7.0])
    beta, beta_dot, drive = ROBOT.wheel_setpoints(0.0, 1.0, 0.5, 2.0, 1.0, current)
    np.testing.assert_array_equal(beta, current)
    np.testing.assert_array_equal(beta_dot, 0.0)
    np.testing.assert_array_equal(drive, 0.0)

    phi0, theta0 = ROBOT.singular_points()[2]  # W3, omega > 0
    beta, beta_dot, drive = ROBOT.wheel_setpoints(1.0, phi0, theta0, 0.3, 0.1, current)
    assert beta[2] == current[2]
    assert beta_dot[2] == 0.0
    # the robot turns about W3's steering axis, so its wheel centre circles the axis at
    # omega*d whatever the angle: omega = sin(pi/4)/0.29908 = 2.3643 rad/s, 0.0520 m/s at d
    # = 0.022 m, 0.6935 rad/s of drive rate
    assert theta0 == pytest.approx(math.pi / 4, abs=1e-5)
    assert drive[2] == pytest.approx(math.sin(theta0) / ROBOT.d_max * 0.022 / 0.075, abs=1e-6)
    assert drive[2] == pytest.approx(0.6935, abs=1e-4)
    assert np.all(np.isfinite(beta_dot))
    assert np.all(beta[[0, 1, 3]] != current[[0, 1, 3]])


def test_wheel_setpoints_broadcast():
    rho = np.array([0.2, 0.5, 1.0])
    phi = np.array([0.1, -2.0, 3.0])
    theta = np.array([0.0, 0.3, -0.4])
    beta, beta_dot, drive = ROBOT.wheel_setpoints(rho, phi, theta, 0.2, 0.1, np.zeros(4))
    assert beta.shape == beta_dot.shape == drive.shape == (3, 4)
    one = ROBOT.wheel_setpoints(rho[1], phi[1], theta[1], 0.2, 0.1, np.zeros(4))
    for a, b in zip((beta, beta_dot, drive), one, strict=True):
        np.testing.assert_allclose(a[1], b)


# -- forward kinematics, eq. (1) ------------------------------------------------------------------


@pytest.mark.parametrize("robot", [ROBOT, three_wheeler()], ids=["cob3", "tri"])
@settings(max_examples=100)
@given(speeds, speeds, rates, rates, rates, st.lists(any_angles, min_size=4, max_size=4))
def test_forward_kinematics_round_trip(robot, vx, vy, om, dphi, dtheta, current):
    rho, phi, theta = twist_to_spherical(vx, vy, om, robot.d_max)
    assume(rho > 1e-3)
    assume(min_unit_speed(robot, phi, theta) > 1e-2)
    current = np.array(current[: robot.M])
    beta, beta_dot, drive = robot.wheel_setpoints(rho, phi, theta, dphi, dtheta, current)
    fvx, fvy, fom, res = robot.forward_kinematics(beta, drive, beta_dot)
    np.testing.assert_allclose((fvx, fvy, fom), (vx, vy, om), atol=1e-9)
    assert res < 1e-9


def test_forward_kinematics_residual_detects_missteered_wheel():
    rho, phi, theta = 0.6, 0.5, 0.3
    beta, beta_dot, drive = ROBOT.wheel_setpoints(rho, phi, theta, 0.2, 0.0, np.zeros(4))
    *_, res = ROBOT.forward_kinematics(beta, drive, beta_dot)
    assert res < 1e-12
    bad = beta.copy()
    bad[1] += 0.3
    *_, res_bad = ROBOT.forward_kinematics(bad, drive, beta_dot)
    assert res_bad > 1e-2


def test_forward_kinematics_broadcast():
    beta = np.zeros((5, 4))
    drive = np.tile(np.arange(5.0)[:, None], (1, 4))
    vx, vy, om, res = ROBOT.forward_kinematics(beta, drive, 0.0)
    assert vx.shape == vy.shape == om.shape == res.shape == (5,)
    np.testing.assert_allclose(vx, ROBOT.wheel_radius * np.arange(5.0))
    np.testing.assert_allclose(np.column_stack([vy, om, res]), 0.0, atol=1e-12)


# -- steer/drive coupling -------------------------------------------------------------------------


@given(st.lists(any_angles, min_size=4, max_size=4), st.lists(rates, min_size=4, max_size=4))
def test_pure_steering_with_compensation_does_not_roll(beta, beta_dot):
    beta, beta_dot = np.array(beta), np.array(beta_dot)
    motor = ROBOT.motor_rate(0.0, beta_dot)
    vx, vy, om, res = ROBOT.forward_kinematics(beta, motor, beta_dot)
    np.testing.assert_allclose((vx, vy, om, res), 0.0, atol=1e-12)
    np.testing.assert_allclose(ROBOT.wheel_speed(motor, beta_dot), 0.0, atol=1e-12)


def test_uncompensated_steering_rolls():
    # Drive motors held, all wheels pointing forward and steering at 2 rad/s: each wheel
    # centre moves at -r*F*b_dot = 0.075*0.20667*2 = 0.031 m/s, robot-fixed, along x.
    beta = np.zeros(4)
    beta_dot = np.full(4, 2.0)
    vx, vy, om, res = ROBOT.forward_kinematics(beta, np.zeros(4), beta_dot)
    assert vx == pytest.approx(0.031, abs=1e-12)
    assert (vy, om, res) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # The compensation has both parts of the model: gear coupling and wheel offset.
    np.testing.assert_allclose(ROBOT.motor_rate(0.0, beta_dot), -0.41333333333333333, rtol=1e-12)


def test_setpoints_compensate_steering_rate():
    # Same motion with and without steering rate: the motor command differs exactly by the
    # coupling/offset term, and forward kinematics still recovers the twist.
    rho, phi, theta = 0.4, 1.2, -0.3
    b0, bd0, d0 = ROBOT.wheel_setpoints(rho, phi, theta, 0.0, 0.0, np.zeros(4))
    b1, bd1, d1 = ROBOT.wheel_setpoints(rho, phi, theta, 1.5, 0.5, np.zeros(4))
    np.testing.assert_array_equal(b0, b1)
    assert np.abs(bd1).min() > 1e-3
    np.testing.assert_allclose(d1 - d0, (-0.5 + 0.022 / 0.075) * bd1, atol=1e-12)
    twist = ROBOT.forward_kinematics(b1, d1, bd1)[:3]
    np.testing.assert_allclose(twist, spherical_to_twist(rho, phi, theta, ROBOT.d_max), atol=1e-12)


def test_factor_vel_is_the_robots():
    # dFactorVel = -coupling + offset/radius of the robot's controller (module docstring)
    assert ROBOT.factor_vel == pytest.approx(-0.5 + 0.022 / 0.075, rel=1e-15)
    assert ROBOT.factor_vel == pytest.approx(-0.20667, abs=1e-5)
    # the mirrored wheel module (centre left of the heading) is a negative offset
    mirrored = Undercarriage.from_dict(ROBOT.to_dict() | {"steer_offset": -0.022})
    assert mirrored.factor_vel == pytest.approx(-0.79333, abs=1e-5)


@pytest.mark.parametrize(
    ("speed", "beta_dot", "motor"),
    [
        # v/r + F*b_dot = 0.3/0.075 - 0.206667*2
        (0.3, 2.0, 3.5866666666666667),
        (0.3, 0.0, 4.0),
        (0.0, 10.0, -2.0666666666666667),  # steering at the limit, wheel at rest
        (-0.45, -10.0, -3.9333333333333333),
        (0.92, 10.0, 10.2),
    ],
)
def test_motor_rate_hand_computed(speed, beta_dot, motor):
    assert float(ROBOT.motor_rate(speed, beta_dot)) == pytest.approx(motor, rel=1e-12)
    assert float(ROBOT.wheel_speed(motor, beta_dot)) == pytest.approx(speed, abs=1e-12)


def test_forward_kinematics_hand_computed():
    # All wheels forward, drive 3.58667 rad/s while steering at 2 rad/s: 0.3 m/s straight on.
    vx, vy, om, res = ROBOT.forward_kinematics(np.zeros(4), np.full(4, 3.5866666666666667), 2.0)
    assert (vx, vy, om, res) == pytest.approx((0.3, 0.0, 0.0, 0.0), abs=1e-12)


def test_pure_rotation_hand_computed():
    # omega = 1 rad/s about the centre: each steering axis moves at |p_i| = 0.299082 m/s, the
    # body point at its wheel centre (0.022 m outboard of the tangent heading) at 0.321082 m/s.
    tangent = np.arctan2(ROBOT.positions[:, 0], -ROBOT.positions[:, 1])
    beta, beta_dot, drive = ROBOT.wheel_setpoints(ROBOT.d_max, 0, 0.5 * math.pi, 0, 0, tangent)
    np.testing.assert_allclose(beta, tangent, atol=1e-12)
    np.testing.assert_allclose(beta_dot, 0.0, atol=1e-12)
    np.testing.assert_allclose(drive, (math.hypot(0.235, 0.185) + 0.022) / 0.075, rtol=1e-12)
    np.testing.assert_allclose(drive, 4.28109, atol=1e-5)
    # flipped branch: the wheel centre is inboard now, 0.277082 m/s backwards
    _, _, back = ROBOT.wheel_setpoints(ROBOT.d_max, 0.0, 0.5 * math.pi, 0, 0, beta + math.pi)
    np.testing.assert_allclose(back, (0.022 - math.hypot(0.235, 0.185)) / 0.075, rtol=1e-12)
    for b, d in ((beta, drive), (beta + math.pi, back)):
        twist = ROBOT.forward_kinematics(b, d, 0.0)
        np.testing.assert_allclose(twist, (0.0, 0.0, 1.0, 0.0), atol=1e-12)


def _pose(t, v0, a, om0, alpha):
    """A planar pose path: position v0*t + a*t^2/2 [m], heading om0*t + alpha*t^2/2 [rad]."""
    return v0 * t + 0.5 * a * t * t, om0 * t + 0.5 * alpha * t * t


def _body_twist(t, v0, a, om0, alpha):
    psi = om0 * t + 0.5 * alpha * t * t
    vw = v0 + a * t
    c, s = math.cos(psi), math.sin(psi)
    return c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1], om0 + alpha * t


@pytest.mark.parametrize("offset", [0.022, -0.022, 0.0])
@settings(max_examples=40, deadline=None)
@given(
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(-1.5, 1.5),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(-3.0, 3.0),
)
def test_wheel_kinematics_match_rolling_without_slip(offset, vx, vy, om, ax, ay, alpha):
    """Independent check of the inverse kinematics against rigid-body motion of the wheel centre.

    Along a pose path with a moving ICM, the wheel centre p_i + d*(sin b, -cos b) is moved by the
    body and by steering; finite differences of its world position give its ground velocity,
    which must be ``r*(motor + coupling*b_dot)`` along the world heading (rolling) and zero
    across it (no side slip).  A model with the offset on the wrong side fails this.
    """
    robot = Undercarriage.from_dict(ROBOT.to_dict() | {"steer_offset": offset})
    v0, a = np.array([vx, vy]), np.array([ax, ay])
    rho, phi, theta = twist_to_spherical(vx, vy, om, robot.d_max)
    assume(rho > 0.05 and min_unit_speed(robot, phi, theta) > 0.05)
    # near the poles (pure rotation) phi and its finite difference are ill-defined
    assume(abs(theta) < 1.4)
    h = 1e-5

    def spherical(t):
        return twist_to_spherical(*_body_twist(t, v0, a, om, alpha), robot.d_max)

    (_, phm, thm), (_, php, thp) = spherical(-h), spherical(h)
    dphi, dtheta = wrap_angle(php - phm) / (2 * h), (thp - thm) / (2 * h)
    beta0 = robot.steering_angles(phi, theta)
    beta, beta_dot, motor = robot.wheel_setpoints(rho, phi, theta, dphi, dtheta, beta0)

    def centre_world(t):
        s = spherical(t)
        b = robot.wheel_setpoints(*s, 0.0, 0.0, beta)[0]
        x, psi = _pose(t, v0, a, om, alpha)
        c = robot.wheel_centres(b)
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        return x + c @ rot.T

    vel = (centre_world(h) - centre_world(-h)) / (2 * h)  # world = robot frame at t = 0
    along = vel[:, 0] * np.cos(beta) + vel[:, 1] * np.sin(beta)
    across = -vel[:, 0] * np.sin(beta) + vel[:, 1] * np.cos(beta)
    roll = motor + robot.steer_drive_coupling * beta_dot
    np.testing.assert_allclose(along, robot.wheel_radius * roll, atol=1e-6)
    np.testing.assert_allclose(across, 0.0, atol=1e-6)


# -- robot data -----------------------------------------------------------------------------------


def test_cob3_preset_data():
    assert ROBOT.M == 4
    assert ROBOT.name == "cob3"
    assert PRESETS["cob3"]() == ROBOT
    np.testing.assert_allclose(np.hypot(*ROBOT.positions.T), ROBOT.d_max, atol=1e-5)
    # Front-left first, counter-clockwise.
    np.testing.assert_array_equal(np.sign(ROBOT.positions), [[1, 1], [-1, 1], [-1, -1], [1, -1]])
    assert not ROBOT.positions.flags.writeable


def test_positions_are_a_readonly_copy():
    pos = np.array([[0.3, 0.0], [-0.2, 0.2], [-0.2, -0.2]])
    robot = Undercarriage.from_dict(three_wheeler().to_dict() | {"positions": pos})
    pos[0, 0] = 99.0
    assert robot.positions[0, 0] == 0.3
    with pytest.raises(ValueError):
        robot.positions[0, 0] = 1.0


def test_dict_round_trip_is_json_able():
    import json

    for robot in (ROBOT, three_wheeler()):
        d = json.loads(json.dumps(robot.to_dict()))
        again = Undercarriage.from_dict(d)
        assert again == robot
        assert hash(again) == hash(robot)
        assert again.to_dict() == robot.to_dict()
    assert three_wheeler() != ROBOT


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"positions": [[0.2, 0.1], [-0.2, 0.1]]}, "at least M = 3"),
        ({"positions": [[0.2, 0.1, 0.0]] * 3}, r"shape \(M, 2\)"),
        ({"positions": [[0.2, 0.1]] * 3}, "coincide"),
        ({"positions": [[0.2, math.nan], [-0.2, 0.1], [0.0, -0.2]]}, "finite"),
        ({"wheel_radius": math.nan}, "wheel_radius must be finite"),
        ({"d_max": math.inf}, "d_max must be finite"),
        ({"steer_rate_max": -1.0}, "steer_rate_max must be > 0"),
        ({"drive_acc_max": 0.0}, "drive_acc_max must be > 0"),
        ({"steer_offset": "0.02"}, "steer_offset must be a number"),
        ({"name": ""}, "name"),
        ({"wheel_base": 0.5}, "unknown key"),
    ],
)
def test_bad_data_raises_config_error(change, match):
    with pytest.raises(ConfigError, match=match):
        Undercarriage.from_dict(ROBOT.to_dict() | change)


def test_missing_key_and_non_mapping():
    d = ROBOT.to_dict()
    del d["d_max"]
    with pytest.raises(ConfigError, match="missing key.*d_max"):
        Undercarriage.from_dict(d)
    with pytest.raises(ConfigError, match="table/dict"):
        Undercarriage.from_dict([1, 2, 3])


def test_negative_offset_and_coupling_allowed():
    robot = Undercarriage.from_dict(ROBOT.to_dict() | {"steer_offset": -0.01})
    assert robot.steer_offset == -0.01


def test_three_wheeler_kinematics():
    robot = three_wheeler()
    assert robot.M == 3
    assert robot.singular_points().shape == (6, 2)
    assert robot.steering_angles(0.3, 0.2).shape == (3,)
    beta, beta_dot, drive = robot.wheel_setpoints(0.5, 0.3, 0.2, 0.1, 0.1, np.zeros(3))
    vx, vy, om, res = robot.forward_kinematics(beta, drive, beta_dot)
    np.testing.assert_allclose(
        (vx, vy, om), spherical_to_twist(0.5, 0.3, 0.2, robot.d_max), atol=1e-12
    )
    assert res < 1e-12


# -- loading --------------------------------------------------------------------------------------


def _to_toml(d: dict) -> str:
    lines = []
    for k, v in d.items():
        if isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v, list):
            lines.append(f"{k} = [" + ", ".join(f"[{x!r}, {y!r}]" for x, y in v) + "]")
        else:
            lines.append(f"{k} = {v!r}")
    return "\n".join(lines) + "\n"


def test_load_preset_and_toml(tmp_path):
    assert load_undercarriage("cob3") == ROBOT
    path = tmp_path / "tri.toml"
    path.write_text(_to_toml(three_wheeler().to_dict()))
    assert load_undercarriage(str(path)) == three_wheeler()
    assert load_undercarriage(path) == three_wheeler()


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown robot 'nope'.*cob3"):
        load_undercarriage("nope")
    with pytest.raises(ConfigError, match="not found"):
        load_undercarriage(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="TOML"):
        load_undercarriage(str(bad))
    extra = tmp_path / "extra.toml"
    extra.write_text(_to_toml(ROBOT.to_dict() | {"colour": "red"}))
    with pytest.raises(ConfigError, match="extra.toml.*unknown key.*colour"):
        load_undercarriage(str(extra))
