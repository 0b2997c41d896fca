"""Temporary: the names this module held, for a benchmark process started before the split
(their homes: :mod:`xvo.synth.jobs`, :mod:`xvo.train.demo`, :mod:`xvo.eval.pairs`). Removed
once that run has finished."""

from ..eval.pairs import constant_prediction, mean_motion, pair_errors
from ..geometry import relative_poses
from ..synth.jobs import SequenceJob, procedural_jobs, render_jobs
from .demo import DemoConfig, ratio_verdict, run_demo

__all__ = ["DemoConfig", "SequenceJob", "constant_prediction", "mean_motion", "pair_errors", "procedural_jobs",
           "ratio_verdict", "relative_poses", "render_jobs", "run_demo"]
