"""The simulated rig: a frame source and an actuator on one simulated plant.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ballplate.interfaces import CAP_ROI, CAP_SETTLE_LEVEL, CAP_STATUS, CAP_TRUTH, Frame


class SimulatedRig:
    """The simulated rig: a :class:`FrameSource` and an :class:`Actuator` on one plant.

    ``read()`` advances the plant (``ballplate.model.sim.Plant``) by one camera
    period, running the inner plate-angle PID per axis on the encoders at
    ``rates.inner_hz`` (ZOH volts over ``steps_per_inner`` physics steps), and
    returns the frame *captured* ``camera.latency`` earlier (the inner loop
    acts on the crank angle read by the encoders, a motor board's view; see
    :func:`ballplate.control.make_crank_pids`; its reference slews toward the
    commanded one at ``limits.tilt_rate_max``): the plant state is
    snapshot at every capture time (frame k at ``k / fps``) and rendered at
    delivery (``k / fps + latency``), only the ROI when one is asked.  The
    latency is rounded to whole inner-loop periods.

    Parameters
    ----------
    params : RigParams
        The rig, with its imperfections and camera noise.
    seed : int
        Seeds the plant and the renderer's noise.
    ball_pos, ball_vel : tuple of float
        Initial ball state, plate frame, m and m/s.
    render : bool
        False for the fast path: frames carry no image, only ``truth``
        (use with :class:`TruthLocator`).
    inner : list of ballplate.control.PID, optional
        Inner PIDs (alpha, beta); default :func:`ballplate.control.make_inner_pids`.

    Capabilities (``ballplate.interfaces``): ``truth``, ``status``,
    ``settle_level``, and ``roi`` when it renders.
    """

    def __init__(
        self,
        params,
        seed: int = 0,
        ball_pos: tuple[float, float] = (0.0, 0.0),
        ball_vel: tuple[float, float] = (0.0, 0.0),
        render: bool = True,
        inner=None,
    ) -> None:
        from ballplate.control.design import make_crank_pids
        from ballplate.model.sim import Plant

        self.params = params
        self.plant = Plant(params, seed=seed, ball_pos=ball_pos, ball_vel=ball_vel)
        self.inner = inner if inner is not None else make_crank_pids(params)
        self._res = params.encoder.resolution
        self._quantise = bool(params.imperfections.encoder_quantisation)
        self._crank_ref = [0.0, 0.0]
        self._ref_now = [0.0, 0.0]
        self._slew = [params.limits.tilt_rate_max / r * params.inner_dt
                      for r in params.linkage.ratio]
        # roi only when frames are rendered (the fast path's frames have no image)
        self.capabilities = frozenset({CAP_TRUTH, CAP_STATUS, CAP_SETTLE_LEVEL}
                                      | ({CAP_ROI} if render else set()))
        self.renderer = None
        if render:
            from ballplate.vision.camera import Camera
            from ballplate.vision.render import Renderer

            self.camera = Camera.from_params(params)
            self.renderer = Renderer(self.camera, params, seed=seed)
        self.tilt_ref = [0.0, 0.0]
        self._n_inner = params.steps_per_inner
        self._inner_dt = params.inner_dt
        self._frame_inner = params.inner_per_frame
        self._lat_inner = int(round(params.camera.latency / params.inner_dt))
        self._k_inner = 0  # inner-loop ticks done
        self._next_frame = 0
        self._captures: list[tuple[int, float, dict[str, Any]]] = []
        self._closed = False
        self._snapshot_due()

    # -- Actuator --
    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        from ballplate.model.dynamics import crank_from_tilt

        self.tilt_ref = [float(tilt_ref[0]), float(tilt_ref[1])]
        c = crank_from_tilt(self.params, np.asarray(self.tilt_ref))
        self._crank_ref = [float(c[0]), float(c[1])]

    def measured_tilt(self) -> np.ndarray:
        return self.plant.measured_tilt()

    def level(self) -> None:
        self.tilt_ref = [0.0, 0.0]
        self._crank_ref = [0.0, 0.0]

    def close(self) -> None:
        self._closed = True

    @property
    def status(self) -> str:
        """The plant's status: ``"ok"`` or ``"ball_left_plate"``."""
        return self.plant.status

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3, wait=None,
                     hold: float = 0.1) -> bool:
        """Level the plate and run the inner loop (no frames) until the encoders read level.

        Also after the ball has left the plate, when :meth:`read` gives no more
        frames: the plant keeps integrating the plate and the motors.  Returns
        True once every encoder tilt has stayed within ``tol`` (rad) for
        ``hold`` s, within ``timeout`` s of plant time.  ``wait`` is ignored
        (the plant's clock is the simulation's own); it keeps the signature of
        ``ballplate.hardware.SerialBoard.settle_level``.
        """
        self.level()
        need = max(1, int(round(hold / self._inner_dt)))
        good = 0
        for _ in range(int(round(timeout / self._inner_dt))):
            self._inner_tick()
            good = good + 1 if float(np.max(np.abs(self.measured_tilt()))) < tol else 0
            if good >= need:
                return True
        return False

    # -- internals --
    def _snapshot_due(self) -> None:
        while self._next_frame * self._frame_inner == self._k_inner:
            pl = self.plant
            self._captures.append((self._next_frame, self._k_inner * self._inner_dt, {
                "ball_pos": pl.ball_position(), "ball_vel": pl.ball_velocity(),
                "tilt": pl.tilt(),
            }))
            self._next_frame += 1

    def encoder_crank(self) -> tuple[float, float]:
        """Crank angles as the encoders read them (whole counts when quantisation is on), rad.

        The same reading as ``Plant.encoder_counts() * resolution``, done on the
        crank angle directly because it runs 500 times per simulated second.
        """
        c = self.plant.crank_angle()
        if self._quantise:
            r = self._res
            return round(c[0] / r) * r, round(c[1] / r) * r
        return float(c[0]), float(c[1])

    def _inner_tick(self) -> None:
        pl = self.plant
        ca, cb = self.encoder_crank()
        # the board slews its reference toward the commanded one at the crank rate
        # equivalent of limits.tilt_rate_max (no steps into the servo at frame times)
        r = self._ref_now
        step = self._slew
        for i in (0, 1):
            d = self._crank_ref[i] - r[i]
            r[i] += min(max(d, -step[i]), step[i])
        pa, pb = self.inner
        pl.step((pa.update(r[0], ca), pb.update(r[1], cb)), self._n_inner)
        self._k_inner += 1
        self._snapshot_due()

    # -- FrameSource --
    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Advance to the next frame's delivery and return it (None once the ball left)."""
        if self._closed or self.plant.status != "ok":
            return None
        while not self._captures:
            self._inner_tick()
        k, t_cap, truth = self._captures[0]
        due = k * self._frame_inner + self._lat_inner
        while self._k_inner < due:
            self._inner_tick()
            if self.plant.status != "ok":
                return None
        self._captures.pop(0)
        if self.renderer is None:
            image = np.zeros((0, 0), np.uint8)
            origin = (0, 0)
        else:
            image = self.renderer.render(truth["tilt"], truth["ball_pos"],
                                         ball_vel=truth["ball_vel"], roi=roi)
            origin = (0, 0) if roi is None else (int(roi[0]), int(roi[1]))
        return Frame(image=image, t_capture=t_cap, index=k, origin=origin,
                     t_delivery=self._k_inner * self._inner_dt, truth=truth)
