"""The learned dynamics of PDDM: a vectorized ensemble of MLPs, its normalizers and its fitting."""

from pddm_torchrl.models.ensemble import (
    EnsembleDynamics,
    EnsembleLinear,
    EnsembleMLP,
    frozen_weights,
)
from pddm_torchrl.models.fit import (
    SymmetryAugmentation,
    evaluate,
    fit,
    make_optimizer,
    train_epoch,
)
from pddm_torchrl.models.normalizer import Normalizer

__all__ = [
    "EnsembleDynamics",
    "EnsembleLinear",
    "EnsembleMLP",
    "Normalizer",
    "SymmetryAugmentation",
    "evaluate",
    "fit",
    "frozen_weights",
    "make_optimizer",
    "train_epoch",
]
