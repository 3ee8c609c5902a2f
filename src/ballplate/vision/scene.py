"""Scene parameters of the renderer for real scenes (pure: no OpenCV).

A :class:`Scene` switches on, one by one, what a real camera sees beyond the
grey default of :class:`ballplate.vision.render.RenderStyle`: a colour (BGR)
ball, plate and table; a point light with the ball's shadow on the plate; a
specular highlight; uneven illumination; brightness that changes during a run;
lens distortion (the camera's own Brown-Conrady model, :meth:`Scene.camera`);
objects that are not the ball (markers, a flat disc of another colour); motion
blur; sensor noise drawn afresh for every frame.

:data:`SCENES` names the scene matrix of ``bench/bench_scenes.py`` and
``tests/vision/test_scenes.py``.  Every value here is an assumption chosen to
look like a lab rig under room light (the grey levels are what an 8-bit sensor
at a sensible exposure gives); none comes from the paper.

Examples
--------
>>> s = SCENES["orange_on_grey"]
>>> s.ball_bgr, s.plate_bgr   # grey levels at lighting 1
((40.0, 120.0, 235.0), (185.0, 185.0, 185.0))
>>> s.replace(shadow=0.5).shadow
0.5
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["SCENES", "Scene", "scene_cases", "silhouette_centre"]

BGR = tuple[float, float, float]


@dataclass(frozen=True)
class Scene:
    """What the renderer draws (all effects off but colour and fresh noise by default).

    Attributes
    ----------
    colour : bool
        Render BGR frames (H, W, 3); False renders grey (the luma of the colours).
    ball_bgr, plate_bgr, floor_bgr, marker_bgr : (float, float, float)
        Colours (B, G, R), grey levels 0-255 at lighting 1: the ball's brightest
        diffuse point, the level plate, the table outside it, the marker dots.
        Assumption: a white ball (240) on a dark matt plate (80), table 40.
    ambient, diffuse : float
        Ball and plate shading ``colour (ambient + diffuse max(0, n . l))``, l the
        unit vector toward the light.  Assumption: 0.7 and 0.3 (as RenderStyle).
    light_pos : (float, float, float)
        Point light, world frame, m.  Assumption: a lamp 1 m above the plate,
        0.3 m off-axis.
    shadow : float
        Fraction of the diffuse light the ball's shadow takes from the plate
        (0: no shadow, 1: only ambient light in the umbra).
    shadow_soft : float
        Width of the shadow's penumbra on the plate, m.  Assumption: 3 mm (a lamp
        of ~5 cm at 1 m, the ball 20 mm above the plate).
    specular, shininess : float
        Peak of the white Blinn-Phong highlight on the ball, grey levels (0: off),
        and its exponent (assumption: 40, a glossy plastic ball).
    uneven : float
        Relative illumination drop at the image corners (vignetting / a lamp's
        falloff, quadratic in the distance from the image centre); 0: even.
    flicker, flicker_period : float
        Brightness change during a run: gain ``1 + flicker sin(2 pi t / period)``
        (t the frame's capture time, s); 0: steady.
    distortion : tuple of float
        Lens distortion ``(k1, k2, p1, p2, k3)`` (OpenCV order) of the camera built
        by :meth:`camera`; () for a pinhole.
    markers : bool
        Draw the 9 calibration markers.
    distractor_xy, distractor_radius, distractor_bgr
        A flat disc of another colour on the plate: centre, plate frame, m (None:
        none), radius, m, and colour.
    motion_blur : bool
        Average the ball over the exposure along its velocity.
    noise_sigma : float or None
        Sensor noise, grey levels (None: ``params.camera.noise_sigma``).
    fresh_noise : bool
        Draw the noise afresh for every frame (True), or read a noise bank drawn
        once at a random offset (False; then an ROI is the same bits as the crop
        of the full frame, as for the grey default).
    """

    colour: bool = True
    ball_bgr: BGR = (240.0, 240.0, 240.0)
    plate_bgr: BGR = (80.0, 80.0, 80.0)
    floor_bgr: BGR = (40.0, 40.0, 40.0)
    marker_bgr: BGR = (30.0, 30.0, 30.0)
    ambient: float = 0.7
    diffuse: float = 0.3
    light_pos: tuple[float, float, float] = (0.3, -0.2, 1.0)
    shadow: float = 0.0
    shadow_soft: float = 0.003
    specular: float = 0.0
    shininess: float = 40.0
    uneven: float = 0.0
    flicker: float = 0.0
    flicker_period: float = 2.0
    distortion: tuple[float, ...] = ()
    markers: bool = True
    distractor_xy: tuple[float, float] | None = None
    distractor_radius: float = 0.015
    distractor_bgr: BGR = (200.0, 90.0, 30.0)
    motion_blur: bool = True
    noise_sigma: float | None = None
    fresh_noise: bool = True

    def __post_init__(self) -> None:
        for name in ("ball_bgr", "plate_bgr", "floor_bgr", "marker_bgr", "distractor_bgr"):
            v = getattr(self, name)
            if len(v) != 3 or not all(0.0 <= float(c) <= 255.0 for c in v):
                raise ValueError(f"Scene.{name} must be 3 grey levels 0-255, got {v}")
        if len(self.distortion) not in (0, 4, 5):
            raise ValueError("Scene.distortion must be () or (k1, k2, p1, p2[, k3])")
        if not (0.0 <= self.shadow <= 1.0 and 0.0 <= self.uneven < 1.0
                and 0.0 <= self.flicker < 1.0):
            raise ValueError("Scene.shadow must be in [0, 1], uneven and flicker in [0, 1)")

    def replace(self, **changes) -> Scene:
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    def gain(self, t: float | None) -> float:
        """Brightness gain at capture time ``t``, s (1 without flicker)."""
        if not self.flicker or t is None:
            return 1.0
        return 1.0 + self.flicker * float(np.sin(2.0 * np.pi * t / self.flicker_period))

    def camera(self, params):
        """The camera of ``params`` with this scene's lens distortion.

        The projection ``M`` of ``params.camera`` is split into ``K [R | t]``
        (paper eq. 5) and rebuilt with ``distortion``: ``M`` stays the pinhole
        part, :meth:`Camera.project` applies the distortion (the same model the
        renderer draws).
        """
        from ballplate.vision.camera import Camera

        cam = Camera.from_params(params)
        if not self.distortion:
            return cam
        K = cam.decompose().K
        return Camera(cam.M, cam.width, cam.height, K=K, dist=np.array(self.distortion))


_GREY185 = (185.0, 185.0, 185.0)
SCENES: dict[str, Scene] = {
    "white_on_dark": Scene(),
    "orange_on_grey": Scene(ball_bgr=(40.0, 120.0, 235.0), plate_bgr=_GREY185,
                            floor_bgr=(60.0, 70.0, 90.0)),
    "white_on_grey": Scene(ball_bgr=(250.0, 250.0, 250.0), plate_bgr=_GREY185,
                           floor_bgr=(60.0, 70.0, 90.0)),
    "dark_on_light": Scene(ball_bgr=(50.0, 45.0, 40.0), plate_bgr=(210.0, 210.0, 205.0),
                           floor_bgr=(90.0, 100.0, 110.0), marker_bgr=(120.0, 120.0, 120.0)),
    "shadow": Scene(shadow=0.8, light_pos=(0.6, -0.4, 0.8)),
    "specular": Scene(ball_bgr=(40.0, 120.0, 235.0), plate_bgr=_GREY185, specular=120.0),
    "low_light": Scene(ball_bgr=(120.0, 120.0, 120.0), plate_bgr=(40.0, 40.0, 40.0),
                       floor_bgr=(20.0, 20.0, 20.0), marker_bgr=(15.0, 15.0, 15.0),
                       noise_sigma=8.0),
    "distortion": Scene(distortion=(-0.25, 0.08, 0.001, -0.001, 0.0)),
    "motion_blur": Scene(),  # run at 0.5 m/s
    "distractor": Scene(ball_bgr=(40.0, 120.0, 235.0), plate_bgr=_GREY185,
                        distractor_xy=(-0.06, 0.03), distractor_bgr=(200.0, 90.0, 30.0)),
    "border": Scene(),  # the ball cut by the image border
    "uneven_flicker": Scene(uneven=0.35, flicker=0.2),
}
"""The scene matrix (the bench and the tests set the ball's speed and place per scene)."""


def silhouette_centre(camera, params, tilt, pos) -> np.ndarray:
    """Where a detector should put the ball: the centre of its outline ellipse, px
    (:meth:`Camera.sphere_image_centre`), moved by the camera's lens distortion."""
    from ballplate.vision.localize import ball_centre_world

    e = camera.sphere_image_centre(ball_centre_world(params, np.asarray(tilt, float),
                                                     np.asarray(pos, float)),
                                   float(params.ball.radius))
    return camera._distort(e) if camera.dist is not None else e


def scene_cases(name: str, camera, params, n: int, seed: int = 0):
    """``n`` ball placements for scene ``name`` of :data:`SCENES`: tilts (n, 2), rad,
    positions (n, 2), m, velocities (n, 2), m/s.

    Tilts within +-0.1 rad and positions within +-100 mm with the ball wholly in
    view; ``"motion_blur"`` moves at 0.5 m/s in a random direction; ``"border"``
    puts the ball's centre within 10 px of the image's right or bottom edge, the
    plate level (the ball cut by the border by up to ~70 % of its radius).
    """
    from ballplate.vision.localize import ball_centre_world

    rng = np.random.default_rng(seed)
    W, H = camera.width, camera.height
    tilts, poss, vels = [], [], []
    c0 = ball_centre_world(params, np.zeros(2), np.zeros(2))
    lim = float(params.plate.half_width) - float(params.ball.radius)
    while len(tilts) < n:
        vel = np.zeros(2)
        if name == "border":
            tilt = np.zeros(2)
            d = rng.uniform(-10, 10)
            uv = (W - 1 + d, rng.uniform(150, 330)) if rng.random() < 0.5 else (
                rng.uniform(350, 550), H - 1 + d)
            C, ray = camera.ray(np.array(uv, float))
            pos = (C + (c0[2] - C[2]) / ray[2] * ray)[:2]
            if np.abs(pos).max() > lim:
                continue
        else:
            tilt = rng.uniform(-0.1, 0.1, 2)
            pos = rng.uniform(-0.1, 0.1, 2)
            if name == "motion_blur":
                a = rng.uniform(0, 2 * np.pi)
                vel = 0.5 * np.array([np.cos(a), np.sin(a)])
            u, v = silhouette_centre(camera, params, tilt, pos)
            if not (30 <= u <= W - 31 and 30 <= v <= H - 31):
                continue
        tilts.append(tilt)
        poss.append(pos)
        vels.append(vel)
    return np.array(tilts), np.array(poss), np.array(vels)
