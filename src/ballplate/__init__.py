"""ballplate: ball-and-plate positioning control with visual feedback.

Implements, and goes beyond, Wu, Fu, Zhang, Xie (2019), "Positioning control of
ball and plate system based on visual feedback": the nonlinear plant (eq. 1-4),
DLT camera calibration (eq. 5-10), ball localisation on the tilted plate
(eq. 11-14) and dual-loop control (eq. 15-16).  SI units inside.

The public API is re-exported here and imported on first use (PEP 562), so
``import ballplate`` and ``ballplate --help`` load no numerics:

>>> import ballplate
>>> p = ballplate.RigParams()
>>> round(p.ball.radius * 1000, 1)    # ball radius, mm
12.7
>>> "lqr" in ballplate.controller_names()
True

Where things live (one module per concept, packages by role):

* :mod:`ballplate.model`: parameters, dynamics (eq. 1-4), kernels, simulator;
* :mod:`ballplate.vision`: camera (eq. 5-6), calibration (eq. 7-10),
  localisation (eq. 11-14), renderer, detector;
* :mod:`ballplate.control`: PID (eq. 16), cascade, LQR, design, estimator, references;
* :mod:`ballplate.rig`: protocol, board firmware, serial board, cameras,
  simulated rig, emulator, pacing, rig file, session, recording;
* on top: :mod:`ballplate.loop` (Fig. 5), :mod:`ballplate.experiments`,
  :mod:`ballplate.plots`, :mod:`ballplate.cli`.
"""

from __future__ import annotations

from ballplate._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # parameters
    "BallParams": "ballplate.model.params",
    "CameraParams": "ballplate.model.params",
    "EncoderParams": "ballplate.model.params",
    "ImperfectionParams": "ballplate.model.params",
    "LimitsParams": "ballplate.model.params",
    "LinkageParams": "ballplate.model.params",
    "MotorParams": "ballplate.model.params",
    "PlateParams": "ballplate.model.params",
    "RatesParams": "ballplate.model.params",
    "RigParams": "ballplate.model.params",
    # alarms
    "Alarm": "ballplate.alarms",
    "AlarmLog": "ballplate.alarms",
    # fault injection
    "FaultSpec": "ballplate.faults",
    "parse_fault": "ballplate.faults",
    # model
    "Plant": "ballplate.model.sim",
    "BatchPlant": "ballplate.model.sim",
    "simulate_voltage": "ballplate.model.sim",
    "simulate_tilt": "ballplate.model.sim",
    # vision
    "Camera": "ballplate.vision.camera",
    "calibrate": "ballplate.vision.calibrate",
    "dlt": "ballplate.vision.calibrate",
    "locate_ball": "ballplate.vision.localize",
    "Renderer": "ballplate.vision.render",
    "BallDetector": "ballplate.vision.detect",
    # control
    "PID": "ballplate.control.pid",
    "PIDGains": "ballplate.control.pid",
    "make_controller": "ballplate.control.registry",
    "controller_names": "ballplate.control.registry",
    "BallEstimator": "ballplate.control.estimate",
    "Step": "ballplate.control.reference",
    "parse_trajectory": "ballplate.control.reference",
    # the loop and the rig
    "Loop": "ballplate.loop",
    "VisionLocator": "ballplate.loop",
    "TruthLocator": "ballplate.loop",
    "SimulatedRig": "ballplate.rig.simulated",
    "load_rig": "ballplate.rig.rigfile",
    "open_rig": "ballplate.rig.session",
    "run_session": "ballplate.rig.session",
    "RunRecorder": "ballplate.rig.record",
    # results
    "RunResult": "ballplate.results",
    # experiments
    "table2": "ballplate.experiments",
    # errors
    "BallplateError": "ballplate.errors",
    "UserError": "ballplate.errors",
    "ParamsError": "ballplate.errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


__getattr__, __dir__ = lazy_exports("ballplate", _EXPORTS, globals())
