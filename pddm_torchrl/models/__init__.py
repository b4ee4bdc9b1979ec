"""The world models of PDDM: the learned ensemble of MLPs (its normalizers and fitting) and the
MuJoCo simulator itself (the ground truth)."""

from pddm_torchrl.models.ensemble import (
    EnsembleDynamics,
    EnsembleLinear,
    EnsembleMLP,
    FrozenEnsembleDynamics,
)
from pddm_torchrl.models.fit import (
    SymmetryAugmentation,
    evaluate,
    fit,
    make_optimizer,
    rollout_windows,
    train_epoch,
)
from pddm_torchrl.models.normalizer import Normalizer
from pddm_torchrl.models.simulator import (
    PhysicsState,
    SimulatorDynamics,
    physics_state,
    with_physics_state,
)

__all__ = [
    "EnsembleDynamics",
    "EnsembleLinear",
    "EnsembleMLP",
    "FrozenEnsembleDynamics",
    "Normalizer",
    "PhysicsState",
    "SimulatorDynamics",
    "SymmetryAugmentation",
    "evaluate",
    "fit",
    "make_optimizer",
    "physics_state",
    "rollout_windows",
    "train_epoch",
    "with_physics_state",
]
