"""registration.refine.icp: convergence, its stopping rule, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest

from registration import InvalidInputError
from registration.refine import icp

from .conftest import assert_pose_close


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
