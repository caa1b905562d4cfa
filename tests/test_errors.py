"""Bad input gets the project's own errors, with messages that name the numbers involved."""

from __future__ import annotations

import numpy as np
import pytest

from registration import (
    DegenerateDataError,
    InvalidInputError,
    ScanregError,
    estimate_rigid_transform,
    fit_line,
    fit_plane,
    fit_sphere,
    synthetic,
)
from registration.robust import LoRansac, Plane, ProsacSampler, Sprt, StoppingCriteria, WeightedSampler, ransac

GOOD = synthetic.plane_points(200, 0.2, 0.01, seed=0).data


def test_error_hierarchy() -> None:
    assert issubclass(InvalidInputError, ScanregError) and issubclass(InvalidInputError, ValueError)
    assert issubclass(DegenerateDataError, InvalidInputError)


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: fit_plane(GOOD[:2], 0.1), r"at least 3 points, got 2"),
        (lambda: fit_sphere(GOOD[:3], 0.1), r"at least 4 points, got 3"),
        (lambda: fit_line(GOOD[:1], 0.1), r"at least 2 points, got 1"),
        (lambda: fit_plane(np.ones((10, 4)), 0.1), r"shape \(N, 3\), got \(10, 4\)"),
        (lambda: fit_plane(np.ones(10), 0.1), r"got \(10,\)"),
        (lambda: fit_line(np.ones((10, 5)), 0.1), r"\(N, 2\) or \(N, 3\), got \(10, 5\)"),
        (lambda: fit_plane([["a", "b", "c"]], 0.1), r"numeric array"),
        (lambda: fit_plane(np.where(np.arange(600).reshape(200, 3) == 7, np.nan, GOOD), 0.1),
         r"1 rows with NaN or inf values \(first at row 2\)"),
        (lambda: fit_plane(np.where(np.arange(600).reshape(200, 3) % 50 == 1, np.inf, GOOD), 0.1),
         r"12 rows with NaN or inf"),
        # past 1e15 (1e200 here) the degeneracy test's eigenvalue solver raised LinAlgError
        (lambda: fit_plane(np.full((10, 3), 1e200), 0.1), r"points: a coordinate reaches 1e\+200, beyond the 1e\+15 supported"),
        (lambda: fit_plane(GOOD.astype(complex), 0.1), r"points must be a real numeric array, got dtype complex128"),
        (lambda: fit_plane([[10**400, 0, 0]] * 5, 0.1), r"points must be a numeric array, got list: int too large"),
        (lambda: fit_plane([[True, False, True]] * 5, 0.1), r"points must be a real numeric array, got dtype bool"),
        (lambda: fit_plane(GOOD, 0.0), r"threshold must be positive and finite, got 0.0"),
        (lambda: fit_plane(GOOD, -1), r"got -1"),
        (lambda: fit_plane(GOOD, float("nan")), r"got nan"),
        (lambda: fit_plane(GOOD, None), r"needs a threshold"),
        (lambda: fit_plane(GOOD, 0.1, confidence=1.0), r"confidence: input should be less than 1, got 1.0"),
        (lambda: fit_plane(GOOD, 0.1, confidence=0.0), r"confidence: input should be greater than 0, got 0.0"),
        (lambda: fit_plane(GOOD, 0.1, max_iterations=0), r"max_iterations: .*got 0"),
        (lambda: fit_plane(GOOD, 0.1, min_iterations=10, max_iterations=5), r"min_iterations \(10\) exceeds max_iterations \(5\)"),
        (lambda: fit_plane(GOOD, 0.1, time_budget=-2.0), r"time_budget: .*got -2.0"),
        (lambda: fit_plane(GOOD, 0.1, method="fancy"), r"unknown scorer 'fancy'"),
        (lambda: fit_plane(GOOD, 0.1, sampler="prosac"), r"needs quality scores"),
        (lambda: fit_plane(GOOD, 0.1, sampler="prosac", quality=np.ones(5)), r"shape \(200,\), got \(5,\)"),
        (lambda: fit_plane(GOOD, 0.1, sampler="weighted", weights=-np.ones(200)), r"non-negative"),
        (lambda: fit_plane(GOOD, 0.1, sampler="weighted", weights=np.r_[1.0, 1.0, np.zeros(198)]),
         r"2 positive weights, need at least 3"),
        (lambda: fit_plane(GOOD, 0.1, verifier="magic"), r"unknown verifier 'magic'"),
        (lambda: fit_plane(GOOD, 0.1, seed=-3), r"non-negative integer, got -3"),
        (lambda: fit_plane(GOOD, 0.1, seed="x"), r"got str"),
        (lambda: estimate_rigid_transform(GOOD, GOOD[:100], 0.1), r"same length, got 200 and 100"),
        (lambda: estimate_rigid_transform(GOOD, GOOD, 0.1, edge_length_ratio=1.5), r"edge_ratio must be in \[0, 1\), got 1.5"),
        (lambda: ransac(GOOD, Plane(), None, scorer="lmeds", verifier="sprt"), r"LMedS has no threshold"),
        (lambda: ransac(GOOD, Plane(), 0.1, min_inliers=500), r"min_inliers is 500 but there are only 200"),
        (lambda: Sprt(epsilon=2.0), r"invalid Sprt: epsilon: input should be less than 1, got 2.0"),
        (lambda: StoppingCriteria(confidence=0.999, bogus=1), r"bogus: unknown option"),
        (lambda: LoRansac(threshold_multiplier=0.5), r"threshold_multiplier"),
        (lambda: ProsacSampler(quality=np.ones(3), beta=0), r"beta"),
        (lambda: WeightedSampler(), r"weights"),
    ],
)
def test_bad_input_raises_clear_error(call, pattern: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidInputError, match=pattern):
        call()


def test_coplanar_data_is_refused_for_a_sphere() -> None:
    flat = GOOD.copy()
    flat[:, 2] = 0.0
    with pytest.raises(DegenerateDataError, match=r"all 200 points are coplanar"):
        fit_sphere(flat, 0.1)


def test_collinear_correspondences_are_refused() -> None:
    t = np.linspace(0, 1, 50)[:, None] * np.array([1.0, 0.0, 0.0])
    with pytest.raises(DegenerateDataError, match=r"all 50 source points are collinear"):
        estimate_rigid_transform(t, t + 1.0, 0.1)


def test_input_is_not_modified() -> None:
    data = GOOD.copy()
    fit_plane(data, 0.05, seed=0)
    np.testing.assert_array_equal(data, GOOD)


def _made_from(interrupt: BaseException) -> SystemError:
    """What numba's dispatcher raises when a signal handler's exception lands in it."""
    try:
        try:
            raise interrupt
        except BaseException as exc:
            raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from exc
    except SystemError as err:
        return err


def test_raise_interrupt_finds_a_ctrl_c_in_the_chain_and_nothing_else() -> None:
    from registration.errors import raise_interrupt

    ctrl_c = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt) as got:
        raise_interrupt(_made_from(ctrl_c))
    assert got.value is ctrl_c
    try:  # implicitly chained (__context__), two deep
        try:
            raise _made_from(ctrl_c)
        except SystemError:
            raise ValueError("while handling it") from None  # noqa: B904 - __context__ is still set
    except ValueError as outer:
        assert outer.__cause__ is None
        with pytest.raises(KeyboardInterrupt):
            raise_interrupt(outer)
    raise_interrupt(_made_from(ValueError("a real error")))  # not an interrupt: returns
    raise_interrupt(SystemError("no cause"))
    a, b = SystemError("a"), SystemError("b")
    a.__context__, b.__context__ = b, a  # a cycle ends the walk
    raise_interrupt(a)
