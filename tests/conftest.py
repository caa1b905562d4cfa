"""Shared fixtures: the real-data folder and pose-error helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` seen from the repository root; skips when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real scans not available: {SHARED_DATA} does not exist")
    return SHARED_DATA


@pytest.fixture(scope="session", autouse=True)
def _warm_engine() -> None:
    from registration.robust import warmup

    warmup()


def rotation_error_deg(r_est: np.ndarray, r_true: np.ndarray) -> float:
    c = (np.trace(np.asarray(r_est).T @ np.asarray(r_true)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def assert_pose_close(t_est: np.ndarray, t_true: np.ndarray, rot_deg: float, trans: float) -> None:
    """Assert a 4x4 pose is within ``rot_deg`` degrees and ``trans`` units of the truth."""
    t_est, t_true = np.asarray(t_est), np.asarray(t_true)
    re = rotation_error_deg(t_est[:3, :3], t_true[:3, :3])
    te = float(np.linalg.norm(t_est[:3, 3] - t_true[:3, 3]))
    assert re <= rot_deg and te <= trans, f"rotation error {re:.4f} deg, translation error {te:.4f}"


def normal_angle_deg(n_est: np.ndarray, n_true: np.ndarray) -> float:
    a = np.asarray(n_est[:3], dtype=float)
    b = np.asarray(n_true[:3], dtype=float)
    c = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, c)))
