"""Odometry covariance matched to the Doppler velocity (lidar/doppler_check.py): pure numpy."""

from __future__ import annotations

import numpy as np
import pytest

from urbannav_gtsam.lidar.doppler_check import (
    DopplerConsistency,
    DopplerVelocity,
    doppler_velocity_enu,
    match_to_doppler,
)

NOMINAL = np.diag([0.07**2, 0.07**2, 3.0**2])  # a KISS-ICP step's claim [m^2]


def _doppler(v_e: float, v_n: float, sigma_mps: float = 0.2) -> DopplerVelocity:
    return DopplerVelocity(np.array([v_e, v_n, 0.0]), np.eye(3) * sigma_mps**2)


def test_agreeing_step_keeps_its_covariance():
    """Within 3 sigma of what both claim (here 0.5 m/s against sqrt(0.07^2 + 0.2^2) = 0.21 m/s)."""
    cov, extra = match_to_doppler(np.array([4.5, 0.0, 0.0]), NOMINAL, 1.0, _doppler(4.0, 0.0))
    assert extra == 0.0
    np.testing.assert_array_equal(cov, NOMINAL)
    _, extra = match_to_doppler(np.array([4.7, 0.0, 0.0]), NOMINAL, 1.0, _doppler(4.0, 0.0))
    assert extra > 0.0  # beyond the band


def test_misreading_step_widened_along_the_disagreement_by_the_excess():
    """ICP reads 1.7 m/s along the street where the Doppler says 4.0 m/s (the covered alley)."""
    cov, extra = match_to_doppler(np.array([0.0, 1.7, 0.0]), NOMINAL, 1.0, _doppler(0.0, 4.0))
    claimed = 0.07**2 + 0.2**2
    assert extra == pytest.approx(np.sqrt(2.3**2 - 9 * claimed))  # beyond 3 sigma of both claims
    # the innovation is now within 3 sigma along north; east and up are untouched
    assert 9 * 0.2**2 + 8 * 0.07**2 + cov[1, 1] == pytest.approx(2.3**2)
    assert cov[0, 0] == pytest.approx(NOMINAL[0, 0]) and cov[2, 2] == pytest.approx(NOMINAL[2, 2])
    assert cov[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_widening_is_continuous_in_the_measurements():
    """No threshold to flip: a tiny change of the step gives a tiny change of the covariance."""
    a, _ = match_to_doppler(np.array([0.0, 1.70, 0.0]), NOMINAL, 1.0, _doppler(0.0, 4.0))
    b, _ = match_to_doppler(np.array([0.0, 1.70 + 1e-6, 0.0]), NOMINAL, 1.0, _doppler(0.0, 4.0))
    assert np.max(np.abs(a - b)) < 1e-5


def test_memory_fades_and_carries_over_a_step_without_doppler():
    check = DopplerConsistency(memory_s=10.0)
    step = np.array([0.0, 1.7, 0.0])
    first = check.widen(100.0, step, NOMINAL, 1.0, _doppler(0.0, 4.0))
    # the next step has no Doppler (the sky closed): still widened, by the faded rate, along north
    carried = check.widen(101.0, step, NOMINAL, 1.0, None)
    extra_first, extra_carried = first[1, 1] - NOMINAL[1, 1], carried[1, 1] - NOMINAL[1, 1]
    assert extra_carried == pytest.approx(extra_first * np.exp(-0.1))
    assert carried[0, 0] == pytest.approx(NOMINAL[0, 0])
    # long after, the memory has faded away
    late = check.widen(200.0, step, NOMINAL, 1.0, None)
    assert late[1, 1] - NOMINAL[1, 1] < 1e-4 * extra_first
    assert check.widened_steps == 3
    check.reset()
    np.testing.assert_array_equal(check.widen(201.0, step, NOMINAL, 1.0, None), NOMINAL)


def test_a_smaller_disagreement_in_another_direction_is_widened_along_its_own():
    """After a large east misreading (a KISS-ICP restart stuck at rest), the next steps read north
    short by less: the faded east memory must not leave them at their nominal centimetres across
    their own disagreement (the default scenario's park: 2.6 m steps at 0.13 m, dragging the
    smoothed track 8.5 m off against 18 satellites)."""
    check = DopplerConsistency(memory_s=10.0)
    check.widen(100.0, np.array([0.0, 0.0, 0.0]), NOMINAL, 1.0, _doppler(8.0, 0.0))  # east 8 m/s
    step = np.array([0.0, 1.7, 0.0])  # north 1.7 m where the Doppler says 4.0 m/s
    cov = check.widen(101.0, step, NOMINAL, 1.0, _doppler(0.0, 4.0))
    own, _ = match_to_doppler(step, NOMINAL, 1.0, _doppler(0.0, 4.0))
    assert cov[1, 1] == pytest.approx(own[1, 1])  # its own disagreement, along north
    assert cov[0, 0] > 10 * NOMINAL[0, 0]  # and the faded east memory
    innovation = step - np.array([0.0, 4.0, 0.0])
    band = np.diag([0.2**2, 0.2**2, 0.0]) + cov
    assert innovation[:2] @ np.linalg.solve(band[:2, :2], innovation[:2]) <= 9.0 + 1e-9


def test_doppler_fix_with_inconsistent_residuals_is_made_weaker():
    r = np.eye(3)
    cov = np.eye(3) * 0.01
    good = doppler_velocity_enu(
        np.zeros(3), cov, np.array([0.1, -0.1, 0.1, -0.1, 0.1, 0.0]), np.full(6, 0.5), r
    )
    bad = doppler_velocity_enu(
        np.zeros(3), cov, np.array([2.0, -2.0, 2.0, -2.0, 2.0, 0.0]), np.full(6, 0.5), r
    )
    np.testing.assert_allclose(good.cov_enu, cov)  # residuals within their sigmas: as claimed
    assert bad.cov_enu[0, 0] == pytest.approx(
        0.01 * (5 * 16) / 2
    )  # a-posteriori variance factor (dof 2)
    assert (
        doppler_velocity_enu(np.zeros(3), cov, np.zeros(3), np.full(3, 0.5), r) is None
    )  # < 4 range rates


def test_bad_input_leaves_the_covariance_alone():
    cov, extra = match_to_doppler(np.array([np.nan, 0.0, 0.0]), NOMINAL, 1.0, _doppler(0.0, 4.0))
    assert extra == 0.0 and cov is not None
    cov, extra = match_to_doppler(np.array([1.0, 0.0, 0.0]), NOMINAL, 0.0, _doppler(0.0, 4.0))
    assert extra == 0.0
