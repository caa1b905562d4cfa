"""The registration pipeline end to end: real pairs from any starting pose, harder variants,
pairs that do not overlap, synthetic scenes (which run everywhere) and bad input."""

from __future__ import annotations

import json
import subprocess
import zlib
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import InvalidInputError, RegistrationConfig, register, synthetic
from registration.io import write_points
from registration.pairs import SHARED_PAIRS, Pair, displaced, load_shared_pair
from registration.poses import read_pose

from .conftest import rotation_error_deg


def _errors(t_est: np.ndarray, t_true: np.ndarray, original: np.ndarray | None = None) -> tuple[float, float]:
    """Rotation and translation errors; with ``original`` (the truth before ``displaced``), in the
    undisplaced source's frame, as the benchmark judges them."""
    from registration.bench.suites import pose_errors

    if original is not None:
        return pose_errors(t_est, t_true, original)
    return rotation_error_deg(t_est[:3, :3], t_true[:3, :3]), float(np.linalg.norm(t_est[:3, 3] - t_true[:3, 3]))


def _check(pair: Pair, source: np.ndarray, t_true: np.ndarray, **cfg: object) -> None:
    res = register(source, pair.target, RegistrationConfig(**cfg))
    re, te = _errors(np.asarray(res.transformation), t_true, pair.T_target_source)
    assert res.success, (pair.name, res.diagnostics)
    assert re < pair.rot_tol_deg and te < pair.trans_tol, (pair.name, re, te, res.diagnostics)
    assert res.transformation.shape == (4, 4) and res.information.shape == (6, 6)
    assert set(res.timings) >= {"preprocess", "features", "matching", "global", "refine", "total"}


def _scene_pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    scene = synthetic.ground_scene(80_000, seed=seed).data
    source = scene[rng.random(scene.shape[0]) < 0.5]
    target = scene[rng.random(scene.shape[0]) < 0.5]
    t = np.eye(4)
    t[:3, :3] = synthetic.random_rotation(rng)
    t[:3, 3] = rng.uniform(-10, 10, size=3)
    return source @ t[:3, :3].T + t[:3, 3], target, np.linalg.inv(t)


def test_synthetic_scene_from_a_random_pose() -> None:
    moved, target, t_true = _scene_pair(1)
    res = register(moved, target, RegistrationConfig(voxel_size=0.5))
    assert res.success, res.diagnostics
    re, te = _errors(np.asarray(res.transformation), t_true)
    assert re < 0.5 and te < 0.1
    assert res.fitness > 0.5 and res.num_inliers >= 15


def test_same_seed_same_result() -> None:
    moved, target, _ = _scene_pair(2)
    a = register(moved, target, RegistrationConfig(voxel_size=0.6, seed=3))
    b = register(moved, target, RegistrationConfig(voxel_size=0.6, seed=3))
    # the engine's part repeats exactly; Open3D's multi-threaded ICP sums in varying order, so
    # the refined pose repeats to rounding only
    assert a.num_inliers == b.num_inliers and a.num_correspondences == b.num_correspondences
    np.testing.assert_allclose(a.transformation, b.transformation, rtol=0, atol=1e-9)


def test_init_fast_path_and_fallback() -> None:
    moved, target, t_true = _scene_pair(4)
    res = register(moved, target, RegistrationConfig(voxel_size=0.5), init=t_true)
    assert res.success and res.diagnostics["path"] == "init"
    wrong = np.eye(4)
    wrong[:3, 3] = [500.0, 0.0, 0.0]
    res = register(moved, target, RegistrationConfig(voxel_size=0.5), init=wrong)
    assert res.success and "init_rejected" in res.diagnostics  # the global estimate took over
    assert _errors(np.asarray(res.transformation), t_true)[0] < 0.5


def test_coarse_to_fine_scales() -> None:
    """The coarse scale solves an easy scene alone; (1.0,) runs at the voxel size only; a pose
    the coarse scale cannot validate makes the fine scale run too."""
    moved, target, t_true = _scene_pair(3)
    two = register(moved, target, RegistrationConfig(voxel_size=0.4))
    assert two.success and [a["scale_voxel_size"] for a in two.diagnostics["attempts"]] == [1.0]
    one = register(moved, target, RegistrationConfig(voxel_size=0.4, scales=(1.0,)))
    assert one.success and [a["scale_voxel_size"] for a in one.diagnostics["attempts"]] == [0.4]
    for res in (two, one):
        assert _errors(np.asarray(res.transformation), t_true)[0] < 0.5
    strict = register(moved, target, RegistrationConfig(voxel_size=0.4, validation={"min_inliers": 10**6}))
    assert not strict.success
    assert [a["scale_voxel_size"] for a in strict.diagnostics["attempts"]] == [1.0, 0.4]


def test_kiss_icp_refinement() -> None:
    """``refine.method="kiss"`` (KISS-ICP's voxel-map registration) ends in a validated pose;
    it once raised a TypeError (a keyword kiss-icp 1.3 renamed)."""
    moved, target, t_true = _scene_pair(1)
    res = register(moved, target, RegistrationConfig(voxel_size=0.5, refine={"method": "kiss"}))
    assert res.success, res.diagnostics
    re, te = _errors(np.asarray(res.transformation), t_true)
    assert re < 0.5 and te < 0.1
    iterations = res.diagnostics["attempts"][-1]["icp"]["iterations"]
    assert len(iterations) >= 1 and all(n is None for n in iterations), iterations


def test_a_small_scan_keeps_a_voxel_size_above_its_spacing() -> None:
    """Without ``voxel_size``, a scan of fewer points than ``voxel_points`` asks for got a voxel
    shrunk by (count / wanted)^2, far below its point spacing (400 points: 1e-6 of the extent),
    and then no features. Now it gets at least its median spacing, and registers."""
    from scipy.spatial import cKDTree

    from registration.pipeline import choose_voxel_size

    moved, target, t_true = _scene_pair(6)
    rng = np.random.default_rng(0)
    small_src = moved[rng.choice(moved.shape[0], 3000, replace=False)]
    small_tgt = target[rng.choice(target.shape[0], 3000, replace=False)]
    spacing = float(np.median(cKDTree(small_tgt).query(small_tgt, k=2)[0][:, 1]))
    v = choose_voxel_size(small_src, small_tgt)  # 12,000 points wanted of 3,000
    assert v >= 0.9 * spacing, (v, spacing)
    res = register(small_src, small_tgt)
    assert res.success, res.diagnostics
    assert _errors(np.asarray(res.transformation), t_true)[0] < 2.0


def test_result_is_immutable_and_json() -> None:
    moved, target, _ = _scene_pair(5)
    res = register(moved, target, RegistrationConfig(voxel_size=0.6))
    with pytest.raises(ValueError):
        res.transformation[0, 0] = 2.0  # type: ignore[index]
    doc = res.to_json()
    assert set(doc) == {"transformation", "success", "fitness", "inlier_rmse", "num_inliers",
                        "num_correspondences", "timings"}
    json.dumps(doc)


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: register(np.zeros((5, 2)), np.zeros((5, 3))), r"source must have shape \(N, 3\), got \(5, 2\)"),
        (lambda: register([[1, 2, 3], [1, 2]], np.zeros((5, 3))), r"source must be a numeric array, got list: "),
        (lambda: register("abc", np.zeros((5, 3))), r"source must be a real numeric array, got dtype <U3"),
        (lambda: register([[True, False, True]] * 20, np.zeros((5, 3))), r"source must be a real numeric array, got dtype bool"),
        (lambda: register(np.random.rand(50, 3).astype(complex), np.random.rand(50, 3)),
         r"source must be a real numeric array, got dtype complex128"),
        (lambda: register(np.random.rand(50, 3), np.full((50, 3), 1e300)),
         r"target: a coordinate reaches 1e\+300, beyond the 1e\+15 supported"),
        (lambda: register(np.random.rand(50, 3), np.random.rand(50, 3), {"voxel_size": 0.1}),
         r"config must be a RegistrationConfig or None, got dict"),
        (lambda: register(np.random.rand(50, 3), np.random.rand(50, 3), init=[[1, 0], [0]]), r"init: not a numeric matrix"),
        (lambda: register(np.random.rand(50, 3), np.random.rand(50, 3), init=np.diag([2.0, 2.0, 2.0, 1.0])),
         r"init: rotation is not orthonormal: max \|R\^T R - I\| = 3 \(tolerance 0.001\)"),
        (lambda: register(np.c_[np.random.rand(2000, 2) * 20, np.zeros(2000)], np.random.rand(3000, 3) * 20,
                          RegistrationConfig(voxel_size=0.5, preprocess={"remove_ground": True})),
         r"source: ground removal keeps 0 of 2000 points, need at least 10"),
        (lambda: register(np.full((50, 3), np.nan), np.random.rand(50, 3)), r"source has 0 usable points"),
        (lambda: register(np.random.rand(50, 3), np.random.rand(50, 3), init=np.eye(3)), r"init: expected a 4x4 \(or 3x4\) matrix, got shape \(3, 3\)"),
        (lambda: RegistrationConfig(voxel_size=-1.0), r"voxel_size: input should be greater than 0, got -1.0"),
        # named for the size asked: the coarse scale's 2.5x was named before
        (lambda: register(np.random.rand(50, 3), np.random.rand(50, 3), RegistrationConfig(voxel_size=1e-300)),
         r"voxel_size 1e-300 is too small for points reaching"),
        (lambda: RegistrationConfig(refine={"method": "magic"}), r"refine: invalid RefineConfig: method: input should be 'point_to_plane', 'gicp', 'kiss' or 'none', got 'magic'$"),
        (lambda: RegistrationConfig(bogus=1), r"bogus: unknown option"),
        (lambda: RegistrationConfig(scales=()), r"scales: "),
        (lambda: RegistrationConfig(scales=(2.0, 0.0)), r"scales\.1: input should be greater than 0, got 0.0"),
    ],
)
def test_bad_input(call, pattern: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidInputError, match=pattern):
        call()


def test_a_scan_without_a_finite_point_is_one_error_and_no_warning(caplog: pytest.LogCaptureFixture) -> None:
    """The CLI prints one line for bad input: drop_nonfinite's warning came first, then the error."""
    with caplog.at_level("DEBUG"), pytest.raises(InvalidInputError, match=r"source has 0 usable points: all 5 have NaN or inf"):
        register(np.full((5, 3), np.nan), np.random.rand(50, 3))
    assert [r for r in caplog.records if r.levelname == "WARNING"] == []


@pytest.fixture(scope="module")
def pairs(shared_data: Path) -> dict[str, Pair]:
    return {name: load_shared_pair(shared_data, name) for name in SHARED_PAIRS}


@pytest.mark.parametrize("name", SHARED_PAIRS)
def test_real_pair_from_a_random_pose(pairs: dict[str, Pair], name: str) -> None:
    pair = pairs[name]
    moved, t_true = displaced(pair, np.random.default_rng(zlib.crc32(name.encode())))
    _check(pair, moved, t_true)


@pytest.mark.parametrize("share", [0.5, 0.3])
def test_kitti_partial_overlap(pairs: dict[str, Pair], share: float) -> None:
    """Keep only the front ``share`` of the source scan (by x in its own frame)."""
    pair = pairs["kitti_0_5"]
    keep = pair.source[:, 0] >= np.quantile(pair.source[:, 0], 1.0 - share)
    moved, t_true = displaced(Pair(pair.name, pair.source[keep], pair.target, pair.T_target_source,
                                   pair.rot_tol_deg, pair.trans_tol), np.random.default_rng(7))
    _check(pair, moved, t_true)


def test_sparser_scans(pairs: dict[str, Pair]) -> None:
    pair = pairs["3dmatch_4_0"]
    sparse = Pair(pair.name, pair.source[::8], pair.target[::8], pair.T_target_source, pair.rot_tol_deg,
                  pair.trans_tol)
    moved, t_true = displaced(sparse, np.random.default_rng(8))
    _check(sparse, moved, t_true)


@pytest.mark.parametrize(("a", "b"), [("kitti_0_1", "bunny_045"), ("hdl", "3dmatch_4_0"), ("kitti_0_5", "hdl"),
                                      ("hdl", "kitti_0_1")])
def test_scans_that_do_not_overlap_are_not_trusted(pairs: dict[str, Pair], a: str, b: str) -> None:
    res = register(pairs[a].source, pairs[b].target)
    assert not res.success, res.diagnostics


def _run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", "from registration.cli import run; run()", *args],
                          capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)


def test_align_command(tmp_path: Path) -> None:
    moved, target, t_true = _scene_pair(6)
    write_points(tmp_path / "s.ply", moved)
    write_points(tmp_path / "t.npy", target)
    out = _run_cli("align", str(tmp_path / "s.ply"), str(tmp_path / "t.npy"), "--voxel-size", "0.5", "--json",
                   "--out", str(tmp_path / "T.txt"))
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["success"] is True
    t = np.asarray(doc["transformation"])
    assert _errors(t, t_true)[0] < 0.5
    np.testing.assert_allclose(read_pose(tmp_path / "T.txt"), t, atol=1e-12)
    # the saved result as --init: the fast path
    out = _run_cli("align", str(tmp_path / "s.ply"), str(tmp_path / "t.npy"), "--voxel-size", "0.5",
                   "--init", str(tmp_path / "T.txt"))
    assert out.returncode == 0, out.stderr


def test_align_command_no_overlap_exits_3(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    write_points(tmp_path / "a.npy", rng.uniform(0, 10, size=(3000, 3)))
    write_points(tmp_path / "b.npy", rng.uniform(100, 200, size=(3000, 3)))
    out = _run_cli("align", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--json")
    assert out.returncode == 3, (out.stdout, out.stderr)
    assert json.loads(out.stdout)["success"] is False


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["align", "/nonexistent.ply", "T"], "no such file"),
        (["align", "S", "T", "--voxel-size", "0"], "voxel_size"),
        (["align", "S", "T", "--init", "/nonexistent.txt"], "nonexistent.txt"),
    ],
)
def test_align_bad_input_exits_2(tmp_path: Path, args: list[str], pattern: str) -> None:
    write_points(tmp_path / "s.npy", np.random.default_rng(0).random((100, 3)))
    args = [str(tmp_path / "s.npy") if a in ("S", "T") else a for a in args]
    out = _run_cli(*args)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert pattern in out.stderr


# (pair, share of the source kept, displacements that must be solved): measured 3/3 (2/3 before
# the second global estimate per scale), 0/3, 0/3
@pytest.mark.parametrize(("name", "share", "min_solved"),
                         [("3dmatch_4_0", 0.5, 3), ("3dmatch_6_0", 0.5, 0), ("3dmatch_4_0", 0.3, 0)])
def test_success_is_only_claimed_when_right_on_a_hard_partial_overlap(pairs: dict[str, Pair], name: str,
                                                                      share: float, min_solved: int) -> None:
    """Part of an indoor fragment (by x in its own frame): the pipeline does not solve every
    displacement, but a result it calls a success must be right."""
    pair = pairs[name]
    keep = pair.source[:, 0] >= np.quantile(pair.source[:, 0], 1.0 - share)
    part = Pair(pair.name, pair.source[keep], pair.target, pair.T_target_source, pair.rot_tol_deg, pair.trans_tol)
    solved = 0
    for seed in range(3):
        moved, t_true = displaced(part, np.random.default_rng(seed))
        res = register(moved, pair.target)
        re, te = _errors(np.asarray(res.transformation), t_true, pair.T_target_source)
        right = re < pair.rot_tol_deg and te < pair.trans_tol
        assert right or not res.success, (seed, re, te, res.diagnostics)
        solved += right and res.success
    assert solved >= min_solved


def _crop(pair: Pair, share: float) -> Pair:
    keep = pair.source[:, 0] >= np.quantile(pair.source[:, 0], 1.0 - share)
    return Pair(pair.name, pair.source[keep], pair.target, pair.T_target_source, pair.rot_tol_deg, pair.trans_tol)


def test_the_recovery_search_finds_the_pose_of_a_30_percent_crop(pairs: dict[str, Pair]) -> None:
    """A 30 % crop of a 3DMatch fragment: wrong poses gather more of the matches than the right
    one, so no scale's estimate is right, and none validates. The recovery search ranks the
    distinct poses by feature agreement and returns the right one from every displacement here,
    unvalidated; with the search off, the estimate is wrong."""
    pair = pairs["3dmatch_4_0"]
    part = _crop(pair, 0.3)
    for seed in range(3):
        moved, t_true = displaced(part, np.random.default_rng(seed))
        res = register(moved, pair.target)
        re, te = _errors(np.asarray(res.transformation), t_true, pair.T_target_source)
        rec = res.diagnostics["recovery"]
        assert re < pair.rot_tol_deg and te < pair.trans_tol, (seed, re, te, rec)
        assert not res.success and rec["replaced"] and rec["agreement"] > rec["previous_agreement"], rec
        assert res.diagnostics["failure"].endswith("returned: the recovery search's pose, not validated")
        if seed == 0:
            off = register(moved, pair.target, RegistrationConfig(recovery={"poses": 0}))
            re, te = _errors(np.asarray(off.transformation), t_true, pair.T_target_source)
            assert not (re < pair.rot_tol_deg and te < pair.trans_tol) and "recovery" not in off.diagnostics


def test_feature_agreement_prefers_the_right_pose() -> None:
    """The recovery search's measure: under the right pose many source points meet a target point
    with a like descriptor, under a turned one few do."""
    from registration.pipeline import FeatureConfig, _Scale

    source, target, t_true = _scene_pair(3)
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    scale = _Scale(source - cs, target - ct, 0.4, FeatureConfig())
    right = np.eye(4)
    right[:3, :3] = t_true[:3, :3]
    right[:3, 3] = t_true[:3, :3] @ cs + t_true[:3, 3] - ct  # t_true between the centred clouds
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # 90 degrees about z, after the right pose
    good, bad = scale.agreement(right, 0.6, 0), scale.agreement(turn @ right, 0.6, 0)
    assert good > 3 * max(bad, 1), (good, bad)
    again = _Scale(source - cs, target - ct, 0.4, FeatureConfig())  # its own descriptors' threshold, seeded
    assert again.agreement(right, 0.6, 0) == good


def test_feature_agreement_leaves_blank_descriptors_out() -> None:
    """Isolated points have all-zero FPFH rows, which would meet each other at distance 0: laid
    on each other by a pose, they count for nothing."""
    from registration.pipeline import FeatureConfig, _Scale

    rng = np.random.default_rng(4)
    lone = rng.uniform(-200.0, 200.0, (300, 3)) + np.array([0.0, 0.0, 500.0])  # 400 m apart: no neighbours
    scale = _Scale(lone, lone.copy(), 0.4, FeatureConfig())
    assert not scale.features("source").any()
    assert scale.agreement(np.eye(4), 0.6, 0) == 0  # every point on itself, none counted


def test_a_registration_that_validates_nowhere_keeps_a_right_estimate(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Validation made impossible (fitness 1.0 required): nothing is trusted, the recovery search
    runs and, the estimate so far being right, keeps it or returns one as right."""
    source, target, t_true = _scene_pair(2)
    strict = RegistrationConfig(validation={"min_fitness": 1.0})
    res = register(source, target, strict)
    rec = res.diagnostics["recovery"]
    assert not res.success and rec["poses"] >= 1 and rec["agreement"] >= 1, rec
    re, te = _errors(np.asarray(res.transformation), t_true)
    assert re < 1.0 and te < 0.3, (re, te, rec)
    assert set(res.timings) == {"preprocess", "features", "matching", "global", "refine", "validate", "total"}
    off = register(source, target, RegistrationConfig(validation={"min_fitness": 1.0}, recovery={"poses": 0}))
    assert "recovery" not in off.diagnostics and not off.success
    # with the finest scale left out of the scales, its features are computed for the search and
    # counted as features (0.4 s of them were counted as validation once): the features' time
    # covers every FPFH call's own time, whatever else the machine is doing
    import registration.features

    fpfh, spent = registration.features.compute_fpfh, []

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fpfh(*args, **kwargs)
        finally:
            spent.append(time.perf_counter() - t0)

    monkeypatch.setattr(registration.features, "compute_fpfh", timed)
    coarse = register(source, target, RegistrationConfig(validation={"min_fitness": 1.0}, scales=(2.5,)))
    assert len(spent) == 4 and coarse.diagnostics["recovery"]["refined"] >= 1, (spent, coarse.diagnostics)
    assert coarse.timings["features"] >= sum(spent), (spent, coarse.timings)


@pytest.mark.parametrize("passed", ["before the search", "after the draw", "after two refinements",
                                    "too near for another refinement", "never"])
def test_the_recovery_search_stops_at_its_deadline(monkeypatch: pytest.MonkeyPatch, passed: str) -> None:
    """``recovery.deadline`` (seconds after the registration started): past it the search does
    not start, or gets no more poses ICP, and the best refined so far is what it found (none:
    the estimate stays). The clock is moved past it at each of those points; a deadline never
    reached changes nothing. A refinement is not started with less time left than the slowest
    one took: the clock moved during the first, to 60 % of the way, leaves 40 %."""
    import time as real_time
    from types import SimpleNamespace

    from registration import global_registration, pipeline

    source, target, _ = _scene_pair(2)
    strict = {"validation": {"min_fitness": 1.0}}
    full = register(source, target, RegistrationConfig(**strict))
    late = [0.0]
    monkeypatch.setattr(pipeline, "time", SimpleNamespace(perf_counter=lambda: real_time.perf_counter() + late[0]))
    draw, refine, in_search = global_registration.pose_hypotheses, pipeline._refine, []

    def drawn(*args: Any, **kwargs: Any) -> Any:
        if passed == "before the search":
            raise AssertionError("the search started past its deadline")
        in_search.append(0)
        poses = draw(*args, **kwargs)
        late[0] = 1e6 if passed == "after the draw" else 0.0
        return poses

    def refined(*args: Any, **kwargs: Any) -> Any:
        out = refine(*args, **kwargs)
        if in_search:
            in_search.append(1)
            if passed == "after two refinements" and len(in_search) == 3:
                late[0] = 1e6
            if passed == "too near for another refinement" and len(in_search) == 2:
                late[0] = 6e4  # (in the first refinement's time: it took 6e4 s)
        return out

    monkeypatch.setattr(global_registration, "pose_hypotheses", drawn)
    monkeypatch.setattr(pipeline, "_refine", refined)
    if passed == "before the search":
        def attempt_then_late(*args: Any) -> Any:
            out = attempt(*args)
            late[0] = 1e6
            return out

        attempt = pipeline._attempt
        monkeypatch.setattr(pipeline, "_attempt", attempt_then_late)
    res = register(source, target, RegistrationConfig(**strict, recovery={"deadline": 1e5}))
    rec, rec_full = res.diagnostics["recovery"], full.diagnostics["recovery"]
    assert not rec_full["cut_by_deadline"] and rec_full["refined"] == min(6, rec_full["poses"]) >= 2, rec_full
    if passed == "never":
        assert rec == rec_full
        # (threaded ICP sums differ from run to run in the last bits: 1e-15 here)
        assert np.allclose(np.asarray(res.transformation), np.asarray(full.transformation), rtol=0.0, atol=1e-9)
        return
    assert rec["cut_by_deadline"] and not res.success, rec
    if passed in ("after two refinements", "too near for another refinement"):
        refined = 2 if passed == "after two refinements" else 1
        assert rec["poses"] == rec_full["poses"] and rec["refined"] == refined, rec
        return
    assert rec["refined"] == 0 and not rec["replaced"], rec
    assert rec["poses"] == (0 if passed == "before the search" else rec_full["poses"]), rec
    assert "recovery search" not in res.diagnostics["failure"]


def test_the_service_bounds_the_global_stage_and_the_recovery_search() -> None:
    """The worker limits each run of the global stage to the budget the service derives from a
    request's deadline, and the recovery search to the deadline itself (in seconds from the
    registration's start); a smaller limit of the request's own configuration stays."""
    from service.worker import _with_limits

    cfg = _with_limits(RegistrationConfig(recovery={"deadline": 0.2}), 0.5, 1.5)
    assert (cfg.global_.time_budget, cfg.recovery.deadline) == (0.5, 0.2)
    cfg = _with_limits(RegistrationConfig(global_={"time_budget": 0.1}), 0.5, 1.5)
    assert (cfg.global_.time_budget, cfg.recovery.deadline) == (0.1, 1.5)
    assert _with_limits(cfg, None, None) is cfg
    # through a worker's message: a registration that validates nowhere, its search past its deadline
    from service.worker import WorkerMaps, handle

    source, target, _ = _scene_pair(2)
    msg = {"op": "align", "source": source, "target": target, "config": RegistrationConfig(validation={
        "min_fitness": 1.0}), "init": None, "time_budget": None, "recovery_deadline": 1e-6, "map": None,
        "install": None, "forget": []}
    answer = handle(WorkerMaps(2), msg)
    assert answer["ok"] and not answer["result"]["success"], answer
    assert answer["result"]["diagnostics"]["recovery"] == {"replaced": False, "poses": 0, "refined": 0,
                                                           "cut_by_deadline": True}


def test_prepared_target_gives_the_same_result() -> None:
    """A target prepared once (a map) and reused: the result of registering to the raw target
    at the same voxel size, with none of the target's work in the timings."""
    from registration import prepare_target

    moved, target, t_true = _scene_pair(9)
    cfg = RegistrationConfig(voxel_size=0.5)
    prepared = prepare_target(target, cfg)
    assert set(prepared.levels) == {2.5, 1.0} and prepared.voxel_size == 0.5
    direct = register(moved, target, cfg)
    reused = register(moved, prepared, cfg)
    assert direct.success and reused.success
    np.testing.assert_allclose(reused.transformation, direct.transformation, rtol=0, atol=1e-9)
    assert reused.num_inliers == direct.num_inliers
    assert _errors(np.asarray(reused.transformation), t_true)[0] < 0.5
    with pytest.raises(InvalidInputError, match="prepared at voxel size 0.5"):
        register(moved, prepared, RegistrationConfig(voxel_size=0.4))
