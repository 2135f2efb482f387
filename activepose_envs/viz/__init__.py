"""Visual episode inspection with rerun.

:class:`RerunRecorder` wraps any ActivePose env and records each reset/step (workcell
meshes and body poses, wrist and world cameras with RGB, depth and mask, the estimate or
the tracker's pose, metrics and events) to an ``.rrd`` file, a spawned viewer or a served
web viewer; agents add their own internals with :meth:`RerunRecorder.log_extras`. The
entity-path layout is documented in :mod:`activepose_envs.viz.recorder`; ``python -m
activepose_apps.inspect`` records one episode from the command line.
"""

from .recorder import RecorderConfig, RerunRecorder, StepEvent, VizSource, default_blueprint
from .scene import SceneConfig, SceneLogger

__all__ = ["RerunRecorder", "RecorderConfig", "StepEvent", "VizSource", "default_blueprint", "SceneConfig",
           "SceneLogger"]
