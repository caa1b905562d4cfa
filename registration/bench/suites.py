"""The registration suites and the cases they are made of.

* ``real``: the pairs of the shared data folder (:data:`registration.pairs.SHARED_PAIRS`) and
  the harder variants of the pipeline issue: ``kitti_0_5`` and ``3dmatch_4_0`` with the source
  cropped to its front 50 % and 30 % (by x in its own frame), and ``3dmatch_4_0`` with every
  8th point of both scans.
* ``synthetic``: pairs of the LiDAR simulator (:func:`registration.simulator.simulated_pair`)
  in one outdoor scene, from one start pose, at baselines of 1 to 30 m and overlaps of 100 %
  down to 30 %.

Every pair's source is then moved by ``repeats`` random rigid motions
(:func:`registration.pairs.displaced`, any rotation) drawn from a generator seeded with
``(seed, crc32(pair name))``: a pair gets the same displacements whichever pairs and methods
are selected, and every method sees exactly the same input.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError
from ..pairs import SHARED_PAIRS, Pair, displaced, load_shared_pair, pose_errors

if TYPE_CHECKING:
    from ..simulator import Scene

__all__ = [
    "Case",
    "PairCase",
    "BenchPair",
    "REAL_VARIANTS",
    "SYNTHETIC_BASELINES",
    "SYNTHETIC_OVERLAPS",
    "real_pair_names",
    "synthetic_pair_names",
    "real_dataset",
    "load_real_pair",
    "SyntheticPairs",
    "pair_cases",
    "warmup_case",
    "pose_errors",
]

FloatArray = NDArray[np.float64]

# name -> (base pair, share of the source kept (front part by x), keep every k-th point of both)
REAL_VARIANTS: dict[str, tuple[str, float, int]] = {
    "kitti_0_5-crop50": ("kitti_0_5", 0.5, 1),
    "kitti_0_5-crop30": ("kitti_0_5", 0.3, 1),
    "3dmatch_4_0-crop50": ("3dmatch_4_0", 0.5, 1),
    "3dmatch_4_0-crop30": ("3dmatch_4_0", 0.3, 1),
    "3dmatch_4_0-sparse8": ("3dmatch_4_0", 1.0, 8),
}
SYNTHETIC_BASELINES = (1.0, 5.0, 10.0, 20.0, 30.0)  # metres between the two sensor origins
SYNTHETIC_OVERLAPS = (1.0, 0.7, 0.5, 0.3)  # share of source points with a target point near
SYNTHETIC_DATASET = "Simulated outdoor LiDAR"


@dataclass(frozen=True, kw_only=True, eq=False)
class Case:
    """One trial of one pair (or engine problem): what a method is given, with the tolerances
    that judge its result. ``trial`` -1 is the warm-up; ``seed`` seeds the method."""

    suite: str
    dataset: str
    pair: str
    trial: int
    seed: int
    rot_tol_deg: float
    trans_tol: float

    def errors(self, model: FloatArray) -> tuple[float, float]:
        """(rotation error in degrees, translation error in scan units) of ``model``."""
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True, eq=False)
class PairCase(Case):
    """A registration trial: ``source`` (N, 3) moved by the trial's displacement, ``target``
    (M, 3), and ``truth``, the ``T_target_source`` of the moved source; ``original``, the
    pair's own, makes :meth:`errors` judge an estimate in the undisplaced source's frame."""

    source: FloatArray
    target: FloatArray
    truth: FloatArray
    original: FloatArray | None = None  # the pair's truth before the displacement: errors in its frame

    def errors(self, model: FloatArray) -> tuple[float, float]:
        return pose_errors(model, self.truth, self.original)


@dataclass(frozen=True)
class BenchPair:
    """A pair of a suite: its dataset group, the pair, and a line for the report."""

    suite: str
    dataset: str
    pair: Pair
    description: str = ""


def real_pair_names() -> tuple[str, ...]:
    return (*SHARED_PAIRS, *REAL_VARIANTS)


def real_dataset(name: str) -> str:
    """The dataset group of a real pair (variants are groups of their own)."""
    base = REAL_VARIANTS[name][0] if name in REAL_VARIANTS else name
    group = {"kitti": "KITTI", "hdl": "HDL LiDAR", "3dmatch": "3DMatch", "bunny": "Stanford bunny"}
    label = next((v for k, v in group.items() if base.startswith(k)), base)
    if name in REAL_VARIANTS:
        _, share, step = REAL_VARIANTS[name]
        label += ", source cropped" if share < 1.0 else f", every {step}th point"
    return label


def load_real_pair(data: Path, name: str, cache: dict[str, Pair] | None = None) -> BenchPair:
    """Pair ``name`` of :func:`real_pair_names` from the shared data folder ``data``; base pairs
    are kept in ``cache`` for the variants built from them."""
    cache = {} if cache is None else cache
    base, share, step = REAL_VARIANTS.get(name, (name, 1.0, 1))
    if base not in cache:
        cache[base] = load_shared_pair(data, base)
    pair = cache[base]
    if name == base:
        return BenchPair("real", real_dataset(name), pair)
    src = pair.source
    notes = []
    if share < 1.0:
        src = src[src[:, 0] >= np.quantile(src[:, 0], 1.0 - share)]
        notes.append(f"source cropped to its front {share:.0%} by x ({src.shape[0]:,} points)")
    tgt = pair.target
    if step > 1:
        src, tgt = src[::step], tgt[::step]
        notes.append(f"every {step}th point of both scans")
    variant = Pair(
        name,
        np.ascontiguousarray(src),
        np.ascontiguousarray(tgt),
        pair.T_target_source,
        pair.rot_tol_deg,
        pair.trans_tol,
    )
    return BenchPair("real", real_dataset(name), variant, f"{base}: " + "; ".join(notes))


def synthetic_pair_names() -> tuple[str, ...]:
    return tuple(f"sim_b{b:g}m_o{round(o * 100)}" for b in SYNTHETIC_BASELINES for o in SYNTHETIC_OVERLAPS)


def _synthetic_parameters(name: str) -> tuple[float, float]:
    for b in SYNTHETIC_BASELINES:
        for o in SYNTHETIC_OVERLAPS:
            if name == f"sim_b{b:g}m_o{round(o * 100)}":
                return b, o
    msg = f"unknown synthetic pair {name!r}; known: {', '.join(synthetic_pair_names())}"
    raise InvalidInputError(msg)


class SyntheticPairs:
    """The simulator's pairs: one outdoor scene (seeded with ``seed``), built on first use, and
    every pair placed from the same start pose (the placement is seeded with ``seed`` too), so
    that pairs differ by their baseline and overlap alone."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self._scene: Scene | None = None

    def load(self, name: str) -> BenchPair:
        from ..simulator import DEFAULT_OVERLAP_RADIUS, outdoor_scene, overlap_ratio, simulated_pair

        baseline, overlap = _synthetic_parameters(name)
        if self._scene is None:
            self._scene = outdoor_scene(self.seed)
        sim = simulated_pair(self.seed, baseline=baseline, overlap=overlap, scene=self._scene)
        reached = overlap_ratio(
            sim.source, sim.target, sim.T_target_source, DEFAULT_OVERLAP_RADIUS["outdoor"]
        )
        pair = Pair(name, sim.source, sim.target, sim.T_target_source, sim.rot_tol_deg, sim.trans_tol)
        return BenchPair(
            "synthetic",
            SYNTHETIC_DATASET,
            pair,
            f"baseline {baseline:g} m, overlap {overlap:.0%} asked, {reached:.0%} reached",
        )


def pair_cases(bp: BenchPair, repeats: int, seed: int) -> list[PairCase]:
    """``repeats`` displaced copies of the pair; displacement ``k`` runs the methods with seed
    ``seed + k``. The displacements depend only on ``seed`` and the pair's name."""
    rng = np.random.default_rng([seed, zlib.crc32(bp.pair.name.encode())])
    cases = []
    for k in range(repeats):
        moved, truth = displaced(bp.pair, rng)
        cases.append(
            PairCase(
                suite=bp.suite,
                dataset=bp.dataset,
                pair=bp.pair.name,
                trial=k,
                seed=seed + k,
                rot_tol_deg=bp.pair.rot_tol_deg,
                trans_tol=bp.pair.trans_tol,
                source=moved,
                target=bp.pair.target,
                truth=truth,
                original=bp.pair.T_target_source,
            )
        )
    return cases


def warmup_case(bp: BenchPair, seed: int) -> PairCase:
    """The pair undisplaced, for every method's first call (trial -1)."""
    return PairCase(
        suite=bp.suite,
        dataset=bp.dataset,
        pair=bp.pair.name,
        trial=-1,
        seed=seed,
        rot_tol_deg=bp.pair.rot_tol_deg,
        trans_tol=bp.pair.trans_tol,
        source=bp.pair.source,
        target=bp.pair.target,
        truth=bp.pair.T_target_source,
    )
