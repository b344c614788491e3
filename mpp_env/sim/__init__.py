"""Simulation of batches of logged scenes: state arrays, vehicle dynamics, sim agents (numpy only)."""

from mpp_env.sim.agents import SIM_AGENTS, IDMParams, LoggedPaths, logged_paths
from mpp_env.sim.dynamics import AgentPose, BicycleModel, DeltaModel, expert_actions, make_dynamics
from mpp_env.sim.state import SimState, advance, put_scene, single_scene, stack_scenes

__all__ = [
    "SIM_AGENTS",
    "AgentPose",
    "BicycleModel",
    "DeltaModel",
    "IDMParams",
    "LoggedPaths",
    "SimState",
    "advance",
    "expert_actions",
    "logged_paths",
    "make_dynamics",
    "put_scene",
    "single_scene",
    "stack_scenes",
]
