"""ballplate_common: the pure core of ballplate.

Math (planner, models, controllers, allocation), vision algorithms, the arm's kinematic model,
and the typed message schemas and key expressions of the bus. Nothing here imports Zenoh or pybullet.
"""
