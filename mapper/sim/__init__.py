"""The simulator: analytic scenes, trajectories, navigation sensors, sonar image formation
and whole dives (see :mod:`mapper.sim.dive`). It never imports the algorithms."""

from mapper.sim.dive import DIVES, DiveSpec, SimFrame, SimulatedDive, simulate_dive
from mapper.sim.scenes import Scene, SceneError, make_scene
from mapper.sim.sonar_model import ImageModel, PixelTruth, SimError, render
from mapper.sim.trajectories import Trajectory, TrajectoryError, make_trajectory

__all__ = [
    "DIVES",
    "DiveSpec",
    "ImageModel",
    "PixelTruth",
    "Scene",
    "SceneError",
    "SimError",
    "SimFrame",
    "SimulatedDive",
    "Trajectory",
    "TrajectoryError",
    "make_scene",
    "make_trajectory",
    "render",
    "simulate_dive",
]
