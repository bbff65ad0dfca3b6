"""Kinematic driver: ideal joint position tracking, the ball by the core's port-Hamiltonian model."""
from .config import KinematicDriverConfig

__all__ = ["KinematicDriverConfig"]
