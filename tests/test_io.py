"""Point files: every supported format read, every bad file refused clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from registration import InvalidInputError
from registration.io import read_points

PTS = np.random.default_rng(0).normal(size=(50, 3))


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii_", [True, False])
def test_open3d_formats(tmp_path: Path, suffix: str, ascii_: bool) -> None:
    p = tmp_path / f"cloud{suffix}"
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(PTS))
    assert o3d.io.write_point_cloud(str(p), pcd, write_ascii=ascii_)
    np.testing.assert_allclose(read_points(p), PTS, atol=1e-5 if ascii_ else 1e-12)


def test_npy_and_text(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.hstack([PTS, np.ones((50, 1))]))
    np.testing.assert_array_equal(read_points(tmp_path / "a.npy"), PTS)
    np.savetxt(tmp_path / "a.xyz", PTS)
    np.testing.assert_allclose(read_points(tmp_path / "a.xyz"), PTS)


@pytest.mark.parametrize(
    ("name", "content", "pattern"),
    [
        ("missing.ply", None, r"no such file"),
        ("empty.ply", b"", r"not a PLY file"),
        ("garbage.pcd", b"\x00\x01hello", r"not a PCD file"),
        ("truncated.ply", b"ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\n", r"no points could be read"),
        ("words.xyz", b"a b c\n", r"not a whitespace-separated table"),
        ("two.xyz", b"1 2\n3 4\n", r"2 columns, need at least 3"),
        ("empty.xyz", b"", r"holds no points"),
        ("bad.npy", b"not numpy", r"not a readable .npy"),
        ("cloud.las", b"xx", r"unsupported file type .las"),
    ],
)
def test_bad_files(tmp_path: Path, name: str, content: bytes | None, pattern: str) -> None:
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_points(p)


def test_wrong_npy_shape(tmp_path: Path) -> None:
    np.save(tmp_path / "flat.npy", np.ones(9))
    with pytest.raises(InvalidInputError, match=r"shape \(9,\)"):
        read_points(tmp_path / "flat.npy")


def test_kitti_bin(tmp_path: Path) -> None:
    raw = np.hstack([PTS, np.full((50, 1), 0.5)]).astype("<f4")
    raw.tofile(tmp_path / "scan.bin")
    np.testing.assert_allclose(read_points(tmp_path / "scan.bin"), PTS, atol=1e-6)
    (tmp_path / "cut.bin").write_bytes(raw.tobytes()[:-3])
    with pytest.raises(InvalidInputError, match=r"797 bytes is not a whole number of KITTI points"):
        read_points(tmp_path / "cut.bin")
