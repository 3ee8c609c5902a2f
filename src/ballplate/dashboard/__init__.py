"""A live dashboard in the browser: watch, steer and tune the rig while it runs.

``ballplate dashboard`` (``docs/dashboard.md``) serves a local web app: the
camera view with its overlay, live plots, click-to-target, trajectories,
controller and gain changes, level / stop / start and a record toggle.

Layers:

* :mod:`ballplate.dashboard.engine`: :class:`LiveLoop`, the closed loop in its
  own thread with a command queue and a snapshot (no web code);
* :mod:`ballplate.dashboard.view`: the camera view, JPEG and overlay made off the
  loop thread (:class:`ViewEncoder`);
* :mod:`ballplate.dashboard.app`: the Starlette app (needs the ``dashboard``
  extra: ``pip install 'ballplate[dashboard]'``).
"""

from ballplate.dashboard.engine import ControlSwitch, DashboardError, LiveLoop, make_trajectory

__all__ = ["ControlSwitch", "DashboardError", "LiveLoop", "make_trajectory"]
