"""pybullet driver: KUKA iiwa + the paper's plate + ball, 1 kHz rigid-body physics."""
from .config import PybulletDriverConfig

__all__ = ["PybulletDriverConfig"]
