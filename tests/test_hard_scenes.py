"""Numerically hard scenes: never a NaN or inf in an answer, never success on a wrong answer.

What can be solved is solved (duplicated points, UTM-sized coordinates, float32 input); what
cannot (a single plane, a corridor that does not pin the translation down, a sphere, scans of a
few points, all points identical) is refused, with a clear error or ``success=False``.
"""

from __future__ import annotations

import numpy as np
import pytest

from registration import InvalidInputError, RegistrationConfig, RegistrationResult, register, synthetic
from registration.pairs import random_motion

UTM = np.array([512_345.0, 4_201_234.0, 120.0])


def _split(scene: np.ndarray, seed: int, keep: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two random samplings of ``scene``, the source moved by a random motion; the truth."""
    rng = np.random.default_rng(seed)
    src = scene[rng.random(len(scene)) < keep]
    tgt = scene[rng.random(len(scene)) < keep]
    d = random_motion(rng, 8.0)
    return src @ d[:3, :3].T + d[:3, 3], tgt, np.linalg.inv(d)


def _errors(t: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    e = np.linalg.inv(truth) @ t
    return float(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)))), float(np.linalg.norm(e[:3, 3]))


def _finite(res: RegistrationResult) -> None:
    assert np.isfinite(res.transformation).all()
    assert np.isfinite([res.fitness, res.inlier_rmse]).all()
    assert np.isfinite(res.information).all()
    assert all(np.isfinite(v) for v in res.timings.values())


def _plane(rng: np.random.Generator, n: int = 40_000) -> np.ndarray:
    g = rng.uniform(-20, 20, (n, 3))
    g[:, 2] = 0.01 * rng.standard_normal(n)
    return g


def _corridor(rng: np.random.Generator, n: int = 60_000) -> np.ndarray:
    """A floor and two walls, 100 m long: nothing fixes the position along the corridor."""
    pts = np.c_[rng.uniform(-50, 50, n), rng.uniform(-2, 2, n), rng.uniform(0, 3, n)]
    kind = rng.integers(0, 3, n)
    pts[kind == 0, 2] = 0.0
    pts[kind == 1, 1] = -2.0
    pts[kind == 2, 1] = 2.0
    return pts


def _sphere(rng: np.random.Generator, n: int = 30_000) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return 5.0 * v / np.linalg.norm(v, axis=1)[:, None]


def _twofold(rng: np.random.Generator, n: int = 60_000) -> np.ndarray:
    """A ground scene and its copy turned 180 degrees about the vertical axis through the
    origin: every pose has a twin that explains the scans as well."""
    half = synthetic.ground_scene(n // 2, seed=int(rng.integers(1 << 30))).data
    half = half[half[:, 0] > 0.5]  # one side of the plane x = 0; the turned copy fills the other
    return np.vstack([half, half * [-1.0, -1.0, 1.0]])


def test_a_twofold_symmetric_scene_is_ambiguous() -> None:
    """Both turns of the scene are equally good answers, so neither may be trusted: the rival
    pose, found among the matches the accepted one leaves, says so."""
    src, tgt, truth = _split(_twofold(np.random.default_rng(4)), seed=5)
    res = register(src, tgt)
    _finite(res)
    rivals = [a["rival"] for a in res.diagnostics["attempts"] if "rival" in a]
    assert not res.success, (_errors(np.asarray(res.transformation), truth), rivals)
    assert rivals and any(r["ambiguous"] and r["rotation_deg"] > 170.0 for r in rivals), rivals
    assert "unambiguous" in res.diagnostics["failure"]


def test_two_samples_of_one_cube_are_not_trusted() -> None:
    """Two random samples of one 10 m cube of points: any of its 24 turns explains them as well
    as the truth, and the matches split among them. Before the weaker rivals were refined, 3 of
    these 8 were trusted at a turn of 120 or 177 degrees."""
    trusted = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        res = register(rng.uniform(0, 10, (3000, 3)), rng.uniform(0, 10, (3000, 3)), RegistrationConfig(seed=0))
        _finite(res)
        if res.success:
            trusted.append((seed, _errors(np.asarray(res.transformation), np.eye(4))))
    assert not trusted, trusted


def test_the_weaker_rivals_are_what_refuse_the_cube() -> None:
    """With rival_refine_ratio at max_rival_ratio or above, only rivals with that share of the
    raw agreement are refined, as before it was 0.5: then the cube's turn is trusted."""
    rng = np.random.default_rng(2)
    a, b = rng.uniform(0, 10, (3000, 3)), rng.uniform(0, 10, (3000, 3))
    res = register(a, b, RegistrationConfig(seed=0))
    failures = [str(x.get("failure")) for a in res.diagnostics["attempts"] for x in (a, *a.get("rejected_poses", ()))]
    assert not res.success and any("unambiguous" in f for f in failures), failures
    strong = register(a, b, RegistrationConfig(seed=0, validation={"rival_refine_ratio": 1.0}))
    rivals = [x["rival"] for x in strong.diagnostics["attempts"] if "rival" in x]
    assert strong.success, (strong.diagnostics.get("failure"), rivals)
    assert rivals and all(r["ratio"] < 0.8 and "refined_fitness" not in r for r in rivals), rivals


def test_the_rival_check_can_be_turned_off() -> None:
    """Without it the same symmetric scene gets one of its two turns, trusted."""
    from registration import RegistrationConfig

    src, tgt, truth = _split(_twofold(np.random.default_rng(4)), seed=5)
    res = register(src, tgt, RegistrationConfig(validation={"max_rival_ratio": None}))
    rot, _ = _errors(np.asarray(res.transformation), truth)
    assert res.success and (rot < 5.0 or rot > 175.0), (rot, res.diagnostics.get("failure"))
    assert all("rival" not in a for a in res.diagnostics["attempts"])


@pytest.mark.parametrize("make", [_plane, _corridor, _sphere], ids=["plane", "corridor", "sphere"])
def test_degenerate_scenes_are_not_trusted(make) -> None:  # type: ignore[no-untyped-def]
    """A plane leaves three degrees of freedom, a corridor one, a sphere three: whatever pose
    comes out, it must not be called trustworthy."""
    src, tgt, truth = _split(make(np.random.default_rng(0)), seed=1)
    res = register(src, tgt)
    _finite(res)
    assert not res.success, (res.diagnostics.get("failure"), _errors(np.asarray(res.transformation), truth))


def test_the_corridor_is_refused_for_being_unconstrained() -> None:
    src, tgt, _ = _split(_corridor(np.random.default_rng(0)), seed=1)
    res = register(src, tgt)
    assert not res.success
    assert all(a["constraint_ratio"] < 0.02 for a in res.diagnostics["attempts"] if "constraint_ratio" in a)


def test_duplicated_points() -> None:
    src, tgt, truth = _split(synthetic.ground_scene(60_000, seed=2).data, seed=3)
    res = register(np.vstack([src, src]), np.vstack([tgt, tgt]))
    _finite(res)
    re, te = _errors(np.asarray(res.transformation), truth)
    assert res.success and re < 1.0 and te < 0.2


def test_all_points_identical_is_a_clear_error() -> None:
    with pytest.raises(InvalidInputError, match="all points coincide"):
        register(np.ones((1000, 3)), np.ones((1000, 3)))


@pytest.mark.parametrize("n", [3, 10, 30, 100])
def test_scans_of_a_few_points(n: int) -> None:
    src, tgt, truth = _split(synthetic.ground_scene(60_000, seed=2).data, seed=4, keep=1.0)
    if n < 10:
        with pytest.raises(InvalidInputError, match=f"source has {n} usable points, need at least 10"):
            register(src[:n], tgt[:n])
        return
    res = register(src[:n], tgt[:n], RegistrationConfig(seed=0))
    _finite(res)
    # The same n points of the scene, one copy displaced: 10 and 30 are too few to trust; 100 at a
    # voxel of their own spacing (it once shrank to nothing below 12,000 points) register right
    rot, trans = _errors(np.asarray(res.transformation), truth)
    assert res.success == (n >= 100), (n, rot, trans, res.diagnostics.get("failure"))
    assert not res.success or (rot < 0.5 and trans < 0.2), (rot, trans)


@pytest.mark.parametrize("where", ["both", "target"])
def test_utm_sized_coordinates(where: str) -> None:
    """Coordinates near (5e5, 4.2e6) m: each cloud is worked on about its own centroid."""
    src, tgt, truth = _split(synthetic.ground_scene(60_000, seed=2).data, seed=5)
    d = np.eye(4)
    d[:3, 3] = UTM
    if where == "both":
        src, tgt, truth = src + UTM, tgt + UTM, d @ truth @ np.linalg.inv(d)
    else:
        tgt, truth = tgt + UTM, d @ truth
    res = register(src, tgt)
    _finite(res)
    assert res.success
    # judged where the points are: a 0.01 deg rotation error moves (0, 0, 0), 4,000 km away, by
    # hundreds of metres, but no point of the scans
    moved = src @ np.asarray(res.transformation)[:3, :3].T + np.asarray(res.transformation)[:3, 3]
    true = src @ truth[:3, :3].T + truth[:3, 3]
    assert float(np.abs(moved - true).max()) < 0.2
    assert _errors(np.asarray(res.transformation), truth)[0] < 1.0


def test_mixed_float32_and_float64() -> None:
    src, tgt, truth = _split(synthetic.ground_scene(60_000, seed=2).data, seed=6)
    res = register(src.astype(np.float32), tgt)
    _finite(res)
    re, te = _errors(np.asarray(res.transformation), truth)
    assert res.success and re < 1.0 and te < 0.2


def test_information_matrix_is_in_the_callers_frame() -> None:
    """The clouds are centred inside; the 6x6 information comes back as if computed on the
    target as given (open3d's point-to-point information of the final pose)."""
    from registration.refine import evaluate_alignment

    src, tgt, _ = _split(synthetic.ground_scene(40_000, seed=2).data, seed=7)
    tgt = tgt + np.array([30.0, -20.0, 5.0])
    res = register(src, tgt, init=None)
    assert res.success
    from registration.preprocess import voxel_downsample

    voxel = res.diagnostics["voxel_size"]
    # the same clouds ICP's last step used (fine clouds, about their centroids), in the callers' frames
    c_s, c_t = src.mean(axis=0), tgt.mean(axis=0)
    s_fine = voxel_downsample(src - c_s, voxel) + c_s
    t_fine = voxel_downsample(tgt - c_t, voxel) + c_t
    _, _, _, info = evaluate_alignment(s_fine, t_fine, np.asarray(res.transformation), 2.0 * voxel)
    np.testing.assert_allclose(res.information, info, rtol=1e-6, atol=1e-6 * float(np.abs(info).max()))


def test_evaluate_alignment_measures_as_open3d_does() -> None:
    """One k-d tree for fitness, RMSE, correspondences and information, equal to Open3D's
    ``evaluate_registration`` and ``get_information_matrix_from_point_clouds``."""
    import open3d as o3d

    from registration.refine import evaluate_alignment

    reg = o3d.pipelines.registration
    rng = np.random.default_rng(3)
    src = rng.uniform(-10.0, 10.0, (5000, 3))
    tgt = src + rng.normal(0.0, 0.05, src.shape) + np.array([3.0, -2.0, 1.0])
    t = np.eye(4)
    t[:3, 3] = [3.02, -2.0, 1.01]
    pc_s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pc_t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    ev = reg.evaluate_registration(pc_s, pc_t, 0.1, t)
    want = np.asarray(reg.get_information_matrix_from_point_clouds(pc_s, pc_t, 0.1, t))
    fit, rmse, n, info = evaluate_alignment(src, tgt, t, 0.1)
    assert 0.3 < fit < 0.95  # some points beyond the distance
    assert fit == pytest.approx(ev.fitness, rel=1e-12) and n == len(ev.correspondence_set)
    assert rmse == pytest.approx(ev.inlier_rmse, rel=1e-9)
    np.testing.assert_allclose(info, want, rtol=1e-9, atol=1e-9 * float(np.abs(want).max()))
    assert evaluate_alignment(src, tgt + 100.0, t, 0.1) == (0.0, 0.0, 0, pytest.approx(np.zeros((6, 6))))


@pytest.mark.parametrize("name", ["sim_b10m_o100", "sim_b30m_o100", "sim_b30m_o30"])
def test_simulated_streets_far_apart_claim_success_only_when_right(name: str) -> None:
    """The benchmark's simulated streets with a short source scan 10-30 m from the target: wrong
    poses (180-degree turns 70-116 m off, one 9 degrees off) once passed every check; the
    constraint ratio and the rival check now refuse them. Success must mean right."""
    from registration import RegistrationConfig
    from registration.bench.suites import SyntheticPairs, pair_cases

    bp = SyntheticPairs(0).load(name)
    for case in pair_cases(bp, 3, 0):
        res = register(case.source, case.target, RegistrationConfig(seed=case.seed))
        _finite(res)
        rot, trans = case.errors(np.asarray(res.transformation))
        right = rot < case.rot_tol_deg and trans < case.trans_tol
        assert right or not res.success, (name, case.trial, rot, trans, res.diagnostics.get("attempts"))
