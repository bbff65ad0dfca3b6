"""Stereo vision of the ball (paper, Sec. VI): Hough initialization, moving-edge tracking with a Tukey-IRLS
fit of the exact perspective silhouette, triangulation under the plate constraint, and a Kalman filter.

Pure numpy / OpenCV / filterpy: no Zenoh, no pybullet.
"""
from .detect import Detection, HoughConfig, HoughDetector, roi_around
from .filter import BallFilter, FilterConfig, FilterUpdate
from .pipeline import BallMeasurement, StereoBallTracker, VisionConfig
from .stereo import (Circle, PlaneFit, SphereView, ViewBounds, ball_radius_range_px, pixels_to_rays,
                     plate_constrained, plate_view_bounds, sphere_view, to_plate, to_world, triangulate,
                     triangulate_views)
from .tracker import CircleTracker, EdgeSampler, EdgeSamples, TrackerConfig, TrackResult, fit_view

__all__ = [
    "BallFilter", "BallMeasurement", "Circle", "CircleTracker", "Detection", "EdgeSampler", "EdgeSamples",
    "FilterConfig", "FilterUpdate", "HoughConfig", "HoughDetector", "PlaneFit", "SphereView",
    "StereoBallTracker", "TrackResult", "TrackerConfig", "ViewBounds", "VisionConfig", "ball_radius_range_px",
    "fit_view", "pixels_to_rays", "plate_constrained", "plate_view_bounds", "roi_around", "sphere_view",
    "to_plate", "to_world", "triangulate", "triangulate_views",
]
