"""When the hypothesis loop stops: the adaptive bound and the other criteria."""

from __future__ import annotations

import enum
import math

from pydantic import Field, model_validator

from ..settings import Settings

__all__ = ["StopReason", "StoppingCriteria", "iteration_bound"]


class StopReason(str, enum.Enum):
    CONFIDENCE = "confidence"  # the adaptive bound N = log(1 - p) / log(1 - w^s) was reached
    MAX_ITERATIONS = "max_iterations"
    CONSENSUS = "consensus"  # the consensus reached the requested size
    TIME_BUDGET = "time_budget"  # anytime answer: the best model when the budget ran out


def iteration_bound(inlier_ratio: float, sample_size: int, confidence: float,
                    false_rejection: float = 0.0) -> float:
    """``log(1 - p) / log(1 - w^s (1 - alpha))``: samples needed to draw one all-inlier sample
    with probability ``p`` (``alpha`` is a verifier's false-rejection rate). Returns ``inf``
    for ``w = 0`` and ``0`` for ``w = 1``."""
    if inlier_ratio <= 0.0:
        return math.inf
    p_good = min(inlier_ratio, 1.0) ** sample_size * (1.0 - false_rejection)
    if p_good >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log1p(-p_good)


class StoppingCriteria(Settings):
    confidence: float = Field(0.999, gt=0, lt=1)
    max_iterations: int = Field(100_000, ge=1, le=2**62)
    min_iterations: int = Field(0, ge=0, le=2**62)
    stop_inliers: int | None = Field(None, ge=1, le=2**62)  # stop once the consensus has this many
    time_budget: float | None = Field(None, gt=0)  # seconds from the call (the first batch always runs); the best model so far is returned

    @model_validator(mode="after")
    def _min_below_max(self) -> StoppingCriteria:
        if self.min_iterations > self.max_iterations:
            msg = f"min_iterations ({self.min_iterations}) exceeds max_iterations ({self.max_iterations})"
            raise ValueError(msg)
        return self
