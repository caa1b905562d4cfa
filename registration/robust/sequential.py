"""Several models from one data set: find one, remove its inliers, repeat."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..errors import DegenerateDataError, InvalidInputError, NoConsensusError
from .estimator import as_generator, ransac
from .models import Model
from .result import RansacResult, readonly

__all__ = ["sequential_ransac"]


def sequential_ransac(
    data: Any,
    model: Model,
    threshold: float | None,
    *,
    min_support: int,
    max_models: int = 10,
    seed: int | np.random.Generator | None = None,
    **options: Any,
) -> list[RansacResult]:
    """Extract up to ``max_models`` models, each with at least ``min_support`` inliers.

    Each result's ``inliers``, ``inlier_mask`` and ``sample`` index the original ``data``.
    The search stops when the remaining points hold no model with enough support. ``options``
    are passed to :func:`ransac` (scorer, verifier, stopping, ...).
    """
    if max_models < 1:
        msg = f"max_models must be at least 1, got {max_models}"
        raise InvalidInputError(msg)
    if min_support <= model.sample_size:
        msg = f"min_support must exceed the sample size {model.sample_size}, got {min_support}"
        raise InvalidInputError(msg)
    rng = as_generator(seed)
    arr = model.prepare(data)
    n = arr.shape[0]
    remaining = np.arange(n)
    found: list[RansacResult] = []
    while len(found) < max_models and remaining.size >= min_support:
        try:
            r = ransac(arr[remaining], model, threshold, seed=rng, min_inliers=min_support, **options)
        except (NoConsensusError, DegenerateDataError):
            break
        idx = remaining[r.inliers]
        mask = np.zeros(n, dtype=bool)
        mask[idx] = True
        found.append(dataclasses.replace(
            r, inliers=readonly(idx), inlier_mask=readonly(mask), sample=readonly(remaining[r.sample]),
        ))
        remaining = np.delete(remaining, r.inliers)
    return found
