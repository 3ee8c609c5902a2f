"""Child process of the dashboard's simulator view: full frames rendered from the true state.

Run as ``python -m ballplate.dashboard._render`` by :class:`ballplate.dashboard.view.ViewEncoder`.
Standard input: one length-prefixed pickle ``(params, seed, quality)``, then per
frame six float64 ``(alpha, beta, x, y, vx, vy)`` (rad, m, m/s).  Standard
output: ``b"ready"`` once compiled, then per frame a 4-byte big-endian length and
the JPEG.  It ends at the end of its input.
"""

from __future__ import annotations

import pickle
import struct
import sys


def main() -> None:
    import cv2

    from ballplate.vision.camera import Camera
    from ballplate.vision.render import Renderer

    inp, out = sys.stdin.buffer, sys.stdout.buffer
    n = struct.unpack(">I", inp.read(4))[0]
    params, seed, quality = pickle.loads(inp.read(n))  # noqa: S301 - our own parent's data
    renderer = Renderer(Camera.from_params(params), params, seed=seed)
    renderer.render((0.0, 0.0), (0.0, 0.0))  # compile before saying ready
    out.write(b"ready")
    out.flush()
    while True:
        data = inp.read(48)
        if len(data) < 48:
            return
        a, b, x, y, vx, vy = struct.unpack("<6d", data)
        img = renderer.render((a, b), (x, y), ball_vel=(vx, vy))
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        jpeg = buf.tobytes() if ok else b""
        out.write(struct.pack(">I", len(jpeg)) + jpeg)
        out.flush()


if __name__ == "__main__":
    main()
