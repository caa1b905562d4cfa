"""registration.refine.icp: convergence, its stopping rule, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest

from registration import InvalidInputError
from registration.refine import icp

from .conftest import assert_pose_close, rotation_error_deg


def _terrain(seed: int) -> np.ndarray:
    """A 20 m x 20 m rolling surface with two walls, 0.1 m apart: every direction constrained."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(-10, 10, 0.1), np.arange(-10, 10, 0.1))
    ground = np.c_[x.ravel(), y.ravel(), (0.4 * np.sin(0.5 * x) * np.cos(0.3 * y)).ravel()]
    h = np.arange(0, 3, 0.1)
    a, b = np.meshgrid(np.arange(-10, 10, 0.1), h)
    walls = np.r_[np.c_[a.ravel(), np.full(a.size, 9.0), b.ravel()], np.c_[np.full(a.size, -9.0), a.ravel(), b.ravel()]]
    return np.r_[ground, walls] + rng.normal(0.0, 0.005, size=(ground.shape[0] + walls.shape[0], 3))


def _moved(points: np.ndarray, deg: float, shift: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """``points`` moved by a rotation of ``deg`` about z and ``shift``; and T_target_source back."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = shift
    source = (points - t[:3, 3]) @ t[:3, :3]  # so that t maps source onto the target
    return source, t


def test_icp_converges_and_its_stopping_rule_ends_levels_early() -> None:
    target = _terrain(0)
    source, truth = _moved(_terrain(1), 4.0, (0.3, -0.2, 0.05))
    steps: dict[float, list[int]] = {}
    poses = {}
    for conv in (1e-9, 1e-4, 0.05):
        seen: list[int] = []
        res = icp(source, target, np.eye(4), voxel_sizes=(0.2,), max_correspondence_distance=0.6,
                  max_iterations=60, convergence=conv, on_iteration=lambda i, t, f, r: seen.append(i))
        steps[conv] = seen
        poses[conv] = res.transformation
        assert res.iterations == (len(seen),)
        plain = icp(source, target, np.eye(4), voxel_sizes=(0.2,), max_correspondence_distance=0.6,
                    max_iterations=60, convergence=conv)
        # the one-iteration-at-a-time path (for a visualiser) takes Open3D's own steps
        np.testing.assert_allclose(plain.transformation, res.transformation, atol=1e-9)
    assert_pose_close(poses[1e-4], truth, 0.05, 0.01)  # the default: within 0.05 deg and 1 cm
    assert_pose_close(poses[1e-9], truth, 0.05, 0.01)
    # a looser rule stops sooner; the tightest runs until the pose stops moving
    assert len(steps[0.05]) < len(steps[1e-4]) <= len(steps[1e-9]) <= 60, {k: len(v) for k, v in steps.items()}


@pytest.mark.parametrize("conv", [0.0, 1.0, -1e-4, float("nan")])
def test_icp_refuses_a_convergence_outside_0_1(conv: float) -> None:
    pts = _terrain(0)[:500]
    with pytest.raises(InvalidInputError, match=r"convergence must be in \(0, 1\)"):
        icp(pts, pts, np.eye(4), voxel_sizes=(0.2,), max_correspondence_distance=0.6, convergence=conv)


def test_icp_reports_iterations_only_where_they_are_known() -> None:
    """Open3D's one-call ICP does not say how many iterations it ran: None, not a made-up -1."""
    target = _terrain(0)
    source, truth = _moved(_terrain(1), 3.0, (0.2, 0.1, 0.0))
    plain = icp(source, target, np.eye(4), voxel_sizes=(0.4, 0.2), max_correspondence_distance=0.6)
    assert plain.iterations == (None, None)
    stepped = icp(source, target, np.eye(4), voxel_sizes=(0.4, 0.2), max_correspondence_distance=0.6,
                  on_iteration=lambda i, t, f, r: None)
    assert all(isinstance(n, int) and n >= 1 for n in stepped.iterations), stepped.iterations
    assert_pose_close(plain.transformation, truth, 0.05, 0.01)


def test_kiss_icp_method_refines_from_a_text_file_pose() -> None:
    """KISS-ICP's registration (``method="kiss"``) converges; a start whose rotation is
    orthonormal to 1e-7 only (6 digits, as read from a text file) is accepted: Sophus would
    abort the process on it, so the nearest rotation is what KISS-ICP gets."""
    target = _terrain(0)
    source, truth = _moved(_terrain(1), 3.0, (0.2, -0.1, 0.02))
    start = np.round(np.eye(4), 6)
    start[:3, :3] = np.round(_moved(target, 1.0, (0.0, 0.0, 0.0))[1][:3, :3], 6)  # 1 degree, 6 digits
    assert rotation_error_deg(start[:3, :3], truth[:3, :3]) > 1.9  # and 0.22 m off
    res = icp(source, target, start, voxel_sizes=(0.4, 0.2), max_correspondence_distance=0.6, method="kiss")
    # point-to-point on a voxel map of 20 points a voxel: looser than point-to-plane's 0.05 deg, 1 cm
    assert_pose_close(res.transformation, truth, 0.3, 0.1)
    assert res.iterations == (None, None) and 0.9 < res.fitness <= 1.0


@pytest.mark.parametrize(("init", "pattern"), [
    (np.diag([2.0, 2.0, 2.0, 1.0]), r"init: rotation is not orthonormal: max \|R\^T R - I\| = 3 \(tolerance 0.001\)"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), r"init: rotation has det -1, expected \+1"),
    (np.eye(3), r"init: expected a 4x4 \(or 3x4\) matrix, got shape \(3, 3\)"),
])
def test_icp_refuses_an_init_that_is_not_rigid(init: np.ndarray, pattern: str) -> None:
    pts = _terrain(0)[:500]
    with pytest.raises(InvalidInputError, match=pattern):
        icp(pts, pts, init, voxel_sizes=(0.2,), max_correspondence_distance=0.6)


def test_icp_distances_of_a_schedule_that_ends_in_the_clouds_as_given(monkeypatch: pytest.MonkeyPatch) -> None:
    """A level's distance is ``max_correspondence_distance`` times its voxel over the smallest
    non-zero one; a final level 0 (the clouds as given) matches within the distance itself.
    (0.5, 0) once gave its 0.5 level half the final level's distance."""
    import registration.refine as refine

    seen: list[tuple[float, float]] = []
    step = refine._icp_step

    def spy(s_pc, t_pc, t, dist, voxel, *args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append((dist, voxel))
        return step(s_pc, t_pc, t, dist, voxel, *args, **kwargs)

    monkeypatch.setattr(refine, "_icp_step", spy)
    pts = _terrain(0)[::4]
    for schedule, expected in (((1.0, 0.5), [2.0, 1.0]), ((0.5, 0.0), [1.0, 1.0]), ((1.0, 0.5, 0.0), [2.0, 1.0, 1.0])):
        seen.clear()
        icp(pts, pts, np.eye(4), voxel_sizes=schedule, max_correspondence_distance=1.0)
        assert [d for d, _ in seen] == expected, (schedule, seen)
