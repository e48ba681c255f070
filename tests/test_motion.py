"""Tests of gonio.devices.motion: the trapezoidal speed profile and the time of a move between poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.motion import (
    move_time,
    move_times,
    trapezoid_time,
    trapezoid_time_scalar,
    trapezoid_travelled,
)
from gonio.devices.rig_model import RigModel

from rig_support import pose_sample


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


# -- the profile -----------------------------------------------------------------------------------


def test_the_two_forms_of_the_trapezoid_time_are_equal():
    """The array form (the planner) and the plain-float form (per cell, per request) are one formula."""
    rng = np.random.default_rng(4)
    for speed, accel in ((1.5707963267948966, 3.141592653589793), (1.0471975511965976, 2.0943951023931953),
                         (2.0, 0.5)):
        ramp = speed * speed / accel
        d = np.concatenate([rng.uniform(0, 4 * ramp, 2000), [0.0, ramp, np.nextafter(ramp, 0), 1e-300, 7.0]])
        array = trapezoid_time(d, speed, accel)
        assert array.tolist() == [trapezoid_time_scalar(float(x), speed, accel) for x in d]
        assert np.array_equal(trapezoid_time(-d, speed, accel), array)  # the array form takes |d|
        # the triangle and the trapezoid meet at the ramp distance
        assert trapezoid_time_scalar(ramp, speed, accel) == pytest.approx(2 * speed / accel)
        assert trapezoid_time_scalar(ramp * (1 + 1e-12), speed, accel) == pytest.approx(2 * speed / accel)
    assert trapezoid_time_scalar(1.0, 1.0, 4.0) == 1.25
    assert trapezoid_time_scalar(0.25, 1.0, 4.0) == 0.5  # on the boundary: a triangle of 2 x 0.25 s


@pytest.mark.parametrize("distance, speed, accel", [(1.0, 1.0, 4.0), (0.1, 1.0, 4.0), (0.25, 1.0, 4.0),
                                                    (5.9, 1.5707963267948966, 3.141592653589793)])
def test_travelled_follows_the_profile_from_rest_to_rest(distance, speed, accel):
    total = trapezoid_time_scalar(distance, speed, accel)
    assert trapezoid_travelled(distance, speed, accel, -1.0) == 0.0
    assert trapezoid_travelled(distance, speed, accel, 0.0) == 0.0
    assert trapezoid_travelled(distance, speed, accel, total) == distance
    assert trapezoid_travelled(distance, speed, accel, total + 1.0) == distance
    assert trapezoid_travelled(distance, speed, accel, total / 2) == pytest.approx(distance / 2)  # symmetric
    t = np.linspace(0, total, 2001)
    s = np.array([trapezoid_travelled(distance, speed, accel, float(x)) for x in t])
    assert np.all(np.diff(s) >= -1e-15)  # never backwards
    v = np.diff(s) / np.diff(t)
    assert v.max() <= speed * (1 + 1e-9)  # never faster than the cruise speed
    assert np.all(np.abs(np.diff(v)) <= accel * (t[1] - t[0]) * 1.01 + 1e-12)  # no jump in speed
    t_acc = min(speed / accel, total / 2)
    assert trapezoid_travelled(distance, speed, accel, t_acc / 2) == pytest.approx(0.5 * accel * (t_acc / 2) ** 2)


def test_axis_travel_time_is_the_profile_of_its_distance(rig):
    axis = rig.axis("light_azimuth")
    assert axis.travel_time(-0.3) == trapezoid_time_scalar(0.3, axis.speed, axis.accel)
    assert axis.travel_time(math.radians(150)) == pytest.approx(150 / 90 + 90 / 180)


# -- moves between poses ---------------------------------------------------------------------------


def test_single_axis_move_time_matches_the_trapezoid(rig):
    home = Pose.from_degrees(0, 30, 0, 30)
    settle = 0.15
    # light azimuth: 90 deg/s, 180 deg/s^2, full speed after 45 degrees of accelerating + braking
    assert rig.move_time(home, Pose.from_degrees(20, 30, 0, 30)) == pytest.approx(2 * math.sqrt(20 / 180) + settle)
    assert rig.move_time(home, Pose.from_degrees(45, 30, 0, 30)) == pytest.approx(2 * math.sqrt(45 / 180) + settle)
    assert rig.move_time(home, Pose.from_degrees(-150, 30, 0, 30)) == pytest.approx(150 / 90 + 90 / 180 + settle)
    # elevation: 60 deg/s, 120 deg/s^2, full speed after 30 degrees
    assert rig.move_time(home, Pose.from_degrees(0, 40, 0, 30)) == pytest.approx(2 * math.sqrt(10 / 120) + settle)
    assert rig.move_time(home, Pose.from_degrees(0, 30, 0, 80)) == pytest.approx(50 / 60 + 60 / 120 + settle)
    # azimuths do not wrap: -170 -> 170 is 340 degrees, not 20
    a, b = Pose.from_degrees(0, 30, -140, 30), Pose.from_degrees(0, 30, 140, 30)
    assert rig.move_time(a, b) == pytest.approx(280 / 90 + 0.5 + settle)


def test_move_time_is_the_slowest_axis_and_zero_for_no_move(rig):
    a = Pose.from_degrees(0, 30, 0, 30)
    b = Pose.from_degrees(20, 80, 10, 35)
    assert rig.move_time(a, b) == pytest.approx(max(2 * math.sqrt(20 / 180), 50 / 60 + 0.5) + 0.15)
    assert rig.move_time(a, a) == 0.0
    assert rig.move_timeout(a, a) == 1.0
    assert rig.move_timeout(a, b) == pytest.approx(2 * rig.move_time(a, b) + 1.0)
    many = rig.move_times(np.array([a.as_tuple(), b.as_tuple()]), np.array(b.as_tuple()))
    assert many == pytest.approx([rig.move_time(a, b), 0.0])


def test_one_pose_move_time_agrees_with_the_vectorised_form(rig):
    """move_time of two Poses takes a plain-float path (the driver's timeout, the simulator's clock, per move)."""
    every = pose_sample(rig)
    one = [Pose(*map(float, row)) for row in every]
    assert [rig.move_time(a, b) for a, b in zip(one, one[1:])] == rig.move_times(every[:-1], every[1:]).tolist()
    assert [move_time(rig, a, b) for a, b in zip(one[:50], one[1:51])] == move_times(rig, every[:50],
                                                                                     every[1:51]).tolist()
    assert rig.move_time(one[0], one[0]) == 0.0
    assert math.isnan(rig.move_time(one[0], Pose(float("nan"), 0.0, 0.0, 0.0)))  # not finite: the array path
