"""Sampling-based MPC planners as TorchRL policies: random shooting, CEM and filtered MPPI."""

from pddm_torchrl.planners.base import PlannerBase
from pddm_torchrl.planners.cem import CEMPlanner
from pddm_torchrl.planners.mppi import FilteredMPPIPlanner, filter_matrix
from pddm_torchrl.planners.random_shooting import RandomShootingPlanner

__all__ = [
    "CEMPlanner",
    "FilteredMPPIPlanner",
    "PlannerBase",
    "RandomShootingPlanner",
    "filter_matrix",
]
