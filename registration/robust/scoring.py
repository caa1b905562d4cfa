"""Scorers: how a hypothesis is judged. Lower cost is better for every scorer.

* :class:`Ransac` - the inlier count (cost ``-inliers``).
* :class:`Msac` - truncated quadratic, ``sum(min(r^2, t^2))`` (Torr and Zisserman 2000).
* :class:`Mlesac` - negative log-likelihood of a Gaussian-inlier / uniform-outlier mixture whose
  inlier ratio is estimated by EM for every hypothesis (Torr and Zisserman 2000).
* :class:`Lmeds` - the least median of squared residuals (Rousseeuw 1984); needs no threshold,
  inliers are those within 2.5 robust standard deviations. Breaks down past 50 % outliers.
"""

from __future__ import annotations

from typing import ClassVar

from scipy.stats import chi2

from ..settings import Settings
from . import _kernels as K

__all__ = ["Scorer", "Ransac", "Msac", "Mlesac", "Lmeds", "SCORERS"]


class Scorer(Settings):
    """A scoring policy; ``kernel_id`` selects its compiled implementation."""

    kernel_id: ClassVar[int]
    needs_threshold: ClassVar[bool] = True


class Ransac(Scorer):
    kernel_id = K.SCORE_RANSAC


class Msac(Scorer):
    kernel_id = K.SCORE_MSAC


class Mlesac(Scorer):
    """``threshold`` is read as the ``inlier_quantile`` of the inlier residual distribution,
    which fixes sigma; outliers are uniform over the data's extent."""

    kernel_id = K.SCORE_MLESAC
    inlier_quantile: float = 0.95

    def sigma(self, threshold: float, dof: int) -> float:
        return float(threshold / chi2.ppf(self.inlier_quantile, dof) ** 0.5)


class Lmeds(Scorer):
    kernel_id = K.SCORE_LMEDS
    needs_threshold = False


SCORERS: dict[str, type[Scorer]] = {"ransac": Ransac, "msac": Msac, "mlesac": Mlesac, "lmeds": Lmeds}
