"""Verifiers: reject bad hypotheses after evaluating only a few data points.

* :class:`Sprt` - randomized RANSAC with the sequential probability ratio test (Matas and Chum
  2005, "Randomized RANSAC with sequential probability ratio test"), with its adaptive
  estimates: ``epsilon`` (inlier ratio of a good model) follows the best model so far,
  ``delta`` (inlier ratio of a bad model) follows the rejected hypotheses, and the decision
  threshold ``A`` is the fixed point of ``A = t_M * C / m_S + 1 + ln A``.
* :class:`Tdd` - the T(d,d) pre-test (Matas and Chum 2002): a hypothesis is evaluated in full
  only if ``d`` random points are all inliers.

The compiled kernels evaluate points in a fixed random order (the engine permutes the data
once per run), so the tests see points in random order as the theory asks.
"""

from __future__ import annotations

import math

from pydantic import Field

from ..settings import Settings

__all__ = ["Verifier", "Sprt", "Tdd", "SprtState", "VERIFIERS"]


class Verifier(Settings):
    """A verification policy."""


class Tdd(Verifier):
    d: int = Field(1, ge=1, le=16)


class Sprt(Verifier):
    """SPRT settings. ``epsilon`` and ``delta`` are the starting guesses; ``model_cost`` is the
    time to fit one hypothesis in units of one point's residual (``t_M`` in the paper)."""

    epsilon: float = Field(0.02, gt=0, lt=1)
    delta: float = Field(0.002, gt=0, lt=1)
    model_cost: float = Field(200.0, gt=0)
    models_per_sample: float = Field(1.0, gt=0)

    def start(self) -> SprtState:
        return SprtState(self)


class SprtState:
    """The adaptive state of one SPRT run."""

    def __init__(self, cfg: Sprt) -> None:
        self.cfg = cfg
        self.epsilon = cfg.epsilon
        self.delta = min(cfg.delta, 0.5 * cfg.epsilon)
        self.num_tests = 0
        self._rej_inliers = 0
        self._rej_evaluated = 0
        self._design()

    def _design(self) -> None:
        e, d = self.epsilon, self.delta
        c = (1 - d) * math.log((1 - d) / (1 - e)) + d * math.log(d / e)
        a0 = self.cfg.model_cost * c / self.cfg.models_per_sample + 1.0
        a = a0
        for _ in range(50):
            nxt = a0 + math.log(a)
            if abs(nxt - a) < 1e-9:
                break
            a = nxt
        self.A = max(a, 1.0 + 1e-9)
        self.log_a = math.log(self.A)
        self.log_in = math.log(d / e)
        self.log_out = math.log((1 - d) / (1 - e))
        self.num_tests += 1

    def update(self, best_inlier_ratio: float, rejected_inliers: int, rejected_evaluated: int,
               all_rejected: bool = False) -> None:
        """After a batch: follow the best model's inlier ratio and the rejected ones' ratio.

        ``all_rejected`` says no hypothesis has passed yet: the guess of ``epsilon`` was too
        high for this data, so it is halved, and ``delta`` kept at most half of it. (Halving
        ``epsilon`` only down to twice ``delta`` deadlocked: the rejected good hypotheses raise
        the estimate of ``delta``, which then held ``epsilon`` up, and every one of 98,845
        hypotheses of a 1 % inlier problem was rejected.)
        """
        self._rej_inliers += rejected_inliers
        self._rej_evaluated += rejected_evaluated
        changed = False
        if all_rejected and self.epsilon > 1e-6:
            self.epsilon = 0.5 * self.epsilon
            self.delta = min(self.delta, 0.5 * self.epsilon)
            changed = True
        if best_inlier_ratio > self.epsilon:
            self.epsilon = min(best_inlier_ratio, 1 - 1e-9)
            changed = True
        if self._rej_evaluated >= 100:
            d_hat = self._rej_inliers / self._rej_evaluated
            d_hat = min(max(d_hat, 1e-6), 0.5 * self.epsilon)
            if abs(d_hat - self.delta) > 0.05 * self.delta:
                self.delta = d_hat
                changed = True
        if changed:
            self._design()

    @property
    def false_rejection(self) -> float:
        """Probability ``alpha ~ 1/A`` that a good hypothesis is rejected."""
        return 1.0 / self.A


VERIFIERS: dict[str, type[Verifier]] = {"sprt": Sprt, "tdd": Tdd}
