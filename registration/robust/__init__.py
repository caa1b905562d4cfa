"""scanreg's robust-estimation engine: RANSAC and its family, for any model.

Policies combined by one loop (:func:`ransac`): a :class:`Model`, a sampler, a scorer, a
verifier, a local optimiser and a stopping rule, each replaceable.
"""

from __future__ import annotations

from .estimator import as_generator, ransac
from .local_optimization import LocalOptimizer, LoRansac
from .models import Line2D, Line3D, Model, Plane, RigidTransform, Sphere
from .result import RansacResult
from .sampling import ProsacSampler, Sampler, UniformSampler, WeightedSampler
from .scoring import Lmeds, Mlesac, Msac, Ransac, Scorer
from .sequential import sequential_ransac
from .stopping import StoppingCriteria, StopReason, iteration_bound
from .verification import Sprt, Tdd, Verifier
from .warmup import warmup

__all__ = [
    "ransac",
    "sequential_ransac",
    "as_generator",
    "warmup",
    "Model",
    "Line2D",
    "Line3D",
    "Plane",
    "Sphere",
    "RigidTransform",
    "Scorer",
    "Ransac",
    "Msac",
    "Mlesac",
    "Lmeds",
    "Sampler",
    "UniformSampler",
    "ProsacSampler",
    "WeightedSampler",
    "Verifier",
    "Sprt",
    "Tdd",
    "LocalOptimizer",
    "LoRansac",
    "StoppingCriteria",
    "StopReason",
    "iteration_bound",
    "RansacResult",
]
