"""xvo: calibration-free, metric-scale monocular visual odometry by cross-modal self-training."""

__version__ = "0.1.0"
