"""One simulated rig behind Gymnasium's ``Env`` API (:class:`BallPlateEnv`).

The rig is :class:`ballplate.gym.core.Rigs` with ``n = 1``: the same kernel as the
vector environment, so a vector environment's rig ``i`` seeded ``s + i`` and this
environment seeded ``s + i`` step the same numbers.  Observations are the
estimator's view (``observation="state"``, docs/gym.md) or the camera's
(``observation="pixels"``: the rendered full frame, downscaled); ``render_mode``
``"rgb_array"`` gives the simulated camera frame with the target drawn on it, and
``"human"`` shows that frame in a window at ``metadata["render_fps"]``
(:class:`ballplate.gym.viewer.FrameViewer`) on every ``reset`` and ``step``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ballplate.control.policy import OBS_CLIP, OBS_LEN
from ballplate.gym.core import EnvConfig, Rigs
from ballplate.model.kernels import readings
from ballplate.model.params import RigParams

OBSERVATIONS = ("state", "pixels")
"""Observation modes: the estimator's view (state), or the camera frame (pixels)."""
PIXEL_SHAPE = (60, 80, 1)
"""Pixel observations: the 480 x 640 frame averaged over 8 x 8 blocks, grey, uint8."""


def observation_space() -> spaces.Box:
    """The state observation space: ``OBS_LEN`` float32 in ``+- OBS_CLIP``."""
    return spaces.Box(-OBS_CLIP, OBS_CLIP, (OBS_LEN,), np.float32)


def action_space() -> spaces.Box:
    """Actions: two float32 in [-1, 1] (tilt references or motor voltages, normalised)."""
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


class BallPlateEnv(gym.Env):
    """A simulated ball-and-plate rig with its board, motors and camera latency.

    Parameters
    ----------
    task : {"hold", "reach", "track"}
    action : {"tilt", "voltage"}
    observation : {"state", "pixels"}
    render_mode : {None, "rgb_array", "human"}
        ``"rgb_array"``: :meth:`render` gives the simulated camera frame (480, 640, 3)
        uint8 with the target (red) drawn on it.  ``"human"``: that frame, with the time
        and the distance to the target, is shown in a matplotlib window on every
        :meth:`reset` and :meth:`step`, at most ``metadata["render_fps"]`` frames per
        second (:class:`~ballplate.gym.viewer.FrameViewer`; raises
        :class:`~ballplate.errors.DisplayError` where no window can be opened, and draws
        off-screen with ``MPLBACKEND=Agg``).  None (the default): nothing is drawn.
    params : RigParams, optional
        The nominal rig (default ``RigParams()``).
    randomize : bool
        Domain randomisation (:class:`~ballplate.gym.core.Randomization`) on or off.
    **config
        Other :class:`~ballplate.gym.core.EnvConfig` fields.

    Examples
    --------
    >>> env = BallPlateEnv(task="reach")
    >>> obs, info = env.reset(seed=0, options={"start": (0.0, 0.0), "target": (0.05, 0.05)})
    >>> obs.shape, obs.dtype, [round(float(v), 2) for v in obs[:2]]
    ((12,), dtype('float32'), [-0.5, -0.5])
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    >>> round(info["distance_m"], 4), terminated, truncated
    (0.0707, False, False)
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 50}

    def __init__(self, task: str = "reach", action: str = "tilt", observation: str = "state",
                 render_mode: str | None = None, params: RigParams | None = None,
                 randomize: bool = True, **config: Any) -> None:
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}, "
                             f"got {observation!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None, 'rgb_array' or 'human', "
                             f"got {render_mode!r}")
        self.params = params or RigParams()
        if not randomize:
            config["randomize"] = None
        self.config = EnvConfig(task=task, action=action, **config)
        self.rigs = Rigs(self.params, 1, self.config)
        self.metadata = {**self.metadata, "render_fps": int(round(self.config.control_hz))}
        self.render_mode = render_mode
        self.observation_mode = observation
        self.action_space = action_space()
        self.observation_space = (observation_space() if observation == "state" else
                                  spaces.Box(0, 255, PIXEL_SHAPE, np.uint8))
        self._renderer: Any = None
        self._camera: Any = None
        self.viewer: Any = None
        if render_mode == "human":
            from ballplate.gym.viewer import FrameViewer

            self.viewer = FrameViewer(self.metadata["render_fps"],
                                      title=f"ballplate {self.config.task}")

    # ---- Gymnasium API ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options`` may fix ``"start"`` and ``"target"`` (m)."""
        super().reset(seed=seed)
        opts = options or {}
        self.rigs.reset(0, self.np_random, opts.get("start"), opts.get("target"))
        obs, info = self._obs(self.rigs.observe(0)), self._info()
        if self.render_mode == "human":
            self._show(info)
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period (``1 / control_hz`` s) under ``action``."""
        a = np.asarray(action, np.float64).reshape(1, 2)
        obs, rew, term = self.rigs.step(a)
        info = self._info()
        if self.render_mode == "human":
            self._show(info)
        return self._obs(obs[0]), float(rew[0]), bool(term[0]), False, info

    def render(self) -> np.ndarray | None:
        """The simulated camera's frame with the target drawn (``rgb_array``), else None
        (``"human"`` draws its window in ``reset`` and ``step``, as Gymnasium asks)."""
        if self.render_mode != "rgb_array":
            return None
        return self._overlay()

    def close(self) -> None:
        """Close the ``human`` window, if any."""
        if self.viewer is not None:
            self.viewer.close()
        super().close()

    # ---- helpers -----------------------------------------------------------------------
    def _show(self, info: dict[str, Any]) -> None:
        self.viewer.show(self._overlay(), f"t = {info['t_s']:5.2f} s   "
                         f"distance = {1e3 * info['distance_m']:6.1f} mm")

    def _overlay(self) -> np.ndarray:
        grey = self._frame()
        rgb = np.repeat(grey[:, :, None], 3, axis=2)
        u, v = self._camera.project(self._world(self.rigs.target(0)))
        h, w = grey.shape
        ui, vi = int(round(float(u))), int(round(float(v)))
        for d in range(-6, 7):  # a red cross on the target
            for uu, vv in ((ui + d, vi), (ui, vi + d)):
                if 0 <= uu < w and 0 <= vv < h:
                    rgb[vv, uu] = (255, 0, 0)
        return rgb

    def _info(self) -> dict[str, Any]:
        r = self.rigs
        return {"distance_m": r.distance(0), "t_s": float(r.k[0]) * r.control_dt}

    def _obs(self, state_obs: np.ndarray) -> np.ndarray:
        if self.observation_mode == "state":
            return state_obs.astype(np.float32)
        frame = self._frame().astype(np.float32)
        h, w, _ = PIXEL_SHAPE
        fh, fw = frame.shape
        small = frame[:h * (fh // h), :w * (fw // w)].reshape(h, fh // h, w, fw // w).mean(
            axis=(1, 3))
        return np.clip(np.rint(small), 0, 255).astype(np.uint8)[:, :, None]

    def _true(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = self.rigs
        out = np.empty(8)
        readings(r.p[0], r.s[0], out)
        return out[0:2].copy(), r.s[0, 0:2].copy(), r.s[0, 2:4].copy()

    def _frame(self) -> np.ndarray:
        if self._renderer is None:
            from ballplate.vision.camera import Camera
            from ballplate.vision.render import Renderer

            self._camera = Camera.from_params(self.params)
            self._renderer = Renderer(self._camera, self.params, seed=0)
        # the frame's noise offsets follow the step count: same seed, same frames
        self._renderer.rng = np.random.default_rng(int(self.rigs.k[0]))
        tilt, pos, vel = self._true()
        return self._renderer.render(tilt, pos, ball_vel=vel)

    def _world(self, xy: np.ndarray) -> np.ndarray:
        from ballplate.model.dynamics import ball_center_world

        tilt, _, _ = self._true()
        return ball_center_world(self.params, np.asarray(xy, float), tilt)


__all__ = ["OBSERVATIONS", "PIXEL_SHAPE", "BallPlateEnv", "action_space", "observation_space"]
