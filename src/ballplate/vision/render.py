"""Synthetic camera frames of the plate, its calibration markers and the ball.

Every pixel is computed analytically from its own coordinates (numba kernel),
so rendering only a region of interest (``roi``, as a camera's ROI readout
does) costs in proportion to its area and gives exactly the pixels of the full
frame rendered with the same noise.

What is drawn (grey levels of the :class:`RenderStyle`):

* the floor, and the square plate (``plate.half_width``) lying at its tilt
  ``R = Ry(beta) Rx(alpha)`` about the centre ``h`` below the surface (eq. 11);
* the 9 calibration markers of Table 1 (dark discs on the plate surface at
  (0, 0), (+-120, 0), (0, +-120), (+-60, +-60) mm), in perspective;
* the ball: the true perspective image of the sphere.  Its coverage is
  anti-aliased with the signed distance to its outline conic (the image of the
  sphere's tangent cone, :meth:`Camera.sphere_dual_conic`), and each pixel is
  shaded by the sphere normal where the pixel's ray meets it (ambient plus
  Lambert, light from above).  Optional motion blur averages the ball over the
  exposure (``params.camera.exposure``) along ``ball_vel``;
* an optional occluder (a dark rectangle above everything, e.g. a finger);
* a global lighting gain, then Gaussian sensor noise (``camera.noise_sigma``):
  a bank of unit normal noise drawn once per renderer, read at a random offset
  drawn per frame from the renderer's one ``numpy.random.Generator`` (the grey
  renderer draws 256 frames' offsets at a time: the same offsets, the generator
  ahead of them; a generator assigned to ``Renderer.rng`` starts afresh).

With a :class:`~ballplate.vision.scene.Scene` (``Renderer(..., scene=...)``) a second
kernel draws real scenes, each effect switchable: BGR colour, a point light with
the ball's shadow on the plate (the ray from each plate point to the light
tested against the sphere, with a penumbra), a Blinn-Phong highlight, uneven
illumination and flicker, lens distortion (each output pixel is undistorted with
the camera's own Brown-Conrady model, then drawn as above), a distractor disc
and sensor noise drawn afresh for every frame.  Without a scene the grey
kernel above runs, unchanged.

Not modelled: rolling shutter, the highlight's reflection on the plate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from ballplate.model.dynamics import plate_rotation, plate_to_world
from ballplate.vision.camera import Camera, CameraModelError

__all__ = ["MARKERS_PLATE", "MARKER_LABELS", "RenderStyle", "Renderer"]

MARKER_LABELS: tuple[str, ...] = ("O", "x+", "y+", "x-", "y-", "x+y+", "x+y-", "x-y+", "x-y-")
"""Marker names, in the row order of the paper's Table 1."""

MARKERS_PLATE: np.ndarray = np.array(
    [
        [0.0, 0.0],
        [0.120, 0.0],
        [0.0, 0.120],
        [-0.120, 0.0],
        [0.0, -0.120],
        [0.060, 0.060],
        [0.060, -0.060],
        [-0.060, 0.060],
        [-0.060, -0.060],
    ]
)
"""Plate coordinates (x, y) of the 9 markers, m (paper Table 1, position 1)."""
MARKERS_PLATE.setflags(write=False)
_MARKERS_C = np.ascontiguousarray(MARKERS_PLATE)

_NOISE_PAD = 64
_OFFSET_BLOCK = 256
"""Frames whose noise offsets the grey renderer draws at once: ``integers(0, 64, size=2 *
256)`` is the same stream as 256 draws of ``size=2`` (each value one 32-bit half of a
64-bit draw, never rejected for a power-of-two range), so the frames are the same."""
# the kernel's occluder (u0, v0, u1, v1) px when there is none (never written; left
# writable so the kernel keeps one signature)
_NO_OCCLUDER = np.zeros(4)


@dataclass(frozen=True)
class RenderStyle:
    """Appearance of the synthetic scene (assumptions, chosen for a usual lab rig).

    Attributes
    ----------
    plate_grey, floor_grey, marker_grey, ball_grey, occluder_grey : float
        Grey levels (0-255) at lighting 1.  Assumptions: a mid-grey matt plate
        (80), a darker floor (40), black marker dots (30), a white ball whose
        brightest point is 240, a dark occluder (25).
    marker_radius : float
        Radius of the marker dots, m.  Assumption: 5 mm.
    ambient, diffuse : float
        Ball shading ``ball_grey (ambient + diffuse max(0, n . L))``.  Assumption:
        0.7 and 0.3 (diffuse ring lights), which keeps the limb at ~170-190,
        well above the plate.
    light : tuple of float
        Direction toward the light, world frame (normalised on use).
        Assumption: from above, slightly off-axis.
    """

    plate_grey: float = 80.0
    floor_grey: float = 40.0
    marker_grey: float = 30.0
    ball_grey: float = 240.0
    occluder_grey: float = 25.0
    marker_radius: float = 0.005
    ambient: float = 0.7
    diffuse: float = 0.3
    light: tuple[float, float, float] = (0.3, -0.2, 1.0)


@numba.njit(cache=True, inline="always")
def _span(lo, hi, x0, w):  # pragma: no cover - compiled
    """Columns ``j`` (first, last + 1) of a row of ``w`` pixels from ``x0`` with
    ``lo <= x0 + j <= hi``; empty for NaN bounds."""
    if not lo <= hi:
        return 0, 0
    lo = max(lo, x0 - 1.0)
    hi = min(hi, x0 + w + 0.0)
    return max(int(math.ceil(lo)) - x0, 0), min(int(math.floor(hi)) - x0 + 1, w)


@numba.njit(cache=True, inline="always")
def _inner_span(Hinv, v, x0, w, inner):  # pragma: no cover - compiled
    """Columns ``j`` (first, last + 1) of a row of ``w`` pixels from ``x0`` (row ``v``)
    whose plate coordinates lie in the square of half-side ``inner`` (m): there the plate's
    coverage ramp is exactly 1.  Empty when ``inner`` is not positive or the homography's
    denominator changes sign along the row."""
    if not inner > 0.0:
        return 0, 0
    b0 = Hinv[0, 1] * v + Hinv[0, 2]
    b1 = Hinv[1, 1] * v + Hinv[1, 2]
    d = Hinv[2, 1] * v + Hinv[2, 2]
    a0, a1, c = Hinv[0, 0], Hinv[1, 0], Hinv[2, 0]
    pa, pb = c * x0 + d, c * (x0 + w - 1) + d
    if pa > 0.0 and pb > 0.0:
        s = 1.0
    elif pa < 0.0 and pb < 0.0:
        s = -1.0
    else:
        return 0, 0
    lo, hi = -np.inf, np.inf
    # |x| <= inner and |y| <= inner with x = (a0 u + b0) / (c u + d), y alike, the
    # denominator of sign s: four inequalities A u + B <= 0
    for k in range(4):
        a, b = (a0, b0) if k < 2 else (a1, b1)
        sg = 1.0 if k % 2 == 0 else -1.0
        A = s * (sg * a - inner * c)
        B = s * (sg * b - inner * d)
        if A > 0.0:
            hi = min(hi, -B / A)
        elif A < 0.0:
            lo = max(lo, -B / A)
        elif B > 0.0:
            return 0, 0
    if not lo <= hi:
        return 0, 0
    # 1e-6 px inside the bounds: their round-off is ~1e-13 px
    j0 = max(int(math.ceil(max(lo, x0 - 1.0) + 1e-6)) - x0, 0)
    j1 = min(int(math.floor(min(hi, x0 + w + 0.0) - 1e-6)) - x0 + 1, w)
    return (j0, j1) if j1 > j0 else (0, 0)


@numba.njit(cache=True, inline="always")
def _patch_inner(Hinv, x0, y0, w, h, inner):  # pragma: no cover - compiled
    """Whether every pixel of the ``w`` x ``h`` patch at ``(x0, y0)`` has its plate
    coordinates strictly inside the square of half-side ``inner`` (m): its four corner
    pixels do, with the homography's denominator of one sign (then the patch maps to the
    convex quadrilateral of their images, inside the square).  False when ``inner`` is not
    positive."""
    if not inner > 0.0 or w <= 0 or h <= 0:
        return False
    sign = 0.0
    for k in range(4):
        u = float(x0 + (w - 1 if k % 2 else 0))
        v = float(y0 + (h - 1 if k >= 2 else 0))
        pw = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
        if not (pw > 0.0 or pw < 0.0):
            return False
        s = 1.0 if pw > 0.0 else -1.0
        if k == 0:
            sign = s
        elif s != sign:
            return False
        x = (Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]) / pw
        y = (Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]) / pw
        if not (abs(x) < inner and abs(y) < inner):
            return False
    return True


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _kernel(
    out, x0, y0, Hinv, half_width, plate_val, floor_val, edge_scale,
    mk_xy, mk_r, mk_val, mk_box,
    conics, centres, rb, cc, ainv, light, ball_peak, ambient, diffuse, ball_box, sboxes,
    occ, occ_val, noise, oy, ox, sigma, gain, inner,
):  # pragma: no cover - compiled
    """One patch, row by row: the plate and markers of every pixel, then each blur sample
    of the ball over the row's span of its outline box (a branch-free loop over the
    pixels, the samples in order: the same sums as pixel by pixel), then occluder,
    lighting, noise and rounding.  Pixels whose plate coordinates lie in the square of
    half-side ``inner`` (m; :func:`_inner_span`, ``inner`` a pixel's worth of the ramp
    inside the plate's edge) are the plate's full grey without their division: the ramp is
    exactly 1 there (``inner`` <= 0: every pixel computed, the reference); a patch whose
    every pixel lies there (:func:`_patch_inner`) skips the rows' spans."""
    h, w = out.shape
    whole = _patch_inner(Hinv, x0, y0, w, h, inner)
    nk = conics.shape[0]
    nmk = mk_xy.shape[0]
    act = np.empty(nmk, np.int64)  # the markers whose box spans this row, in order
    row = np.empty(w)  # the row's grey values before noise
    acc = np.empty(w)  # the ball's coverage-weighted shading minus the background, summed
    rx = np.empty(w)  # the pixel rays (ainv (u, v, 1)) and their squared length
    ry = np.empty(w)
    rz = np.empty(w)
    ra = np.empty(w)
    # per blur sample: the camera centre from the ball centre and |oc|^2 - r^2 (the ray-sphere
    # terms that do not depend on the pixel)
    oc = np.empty((nk, 4))
    for k in range(nk):
        oc[k, 0] = cc[0] - centres[k, 0]
        oc[k, 1] = cc[1] - centres[k, 1]
        oc[k, 2] = cc[2] - centres[k, 2]
        oc[k, 3] = oc[k, 0] * oc[k, 0] + oc[k, 1] * oc[k, 1] + oc[k, 2] * oc[k, 2] - rb * rb
    l0, l1, l2 = light[0], light[1], light[2]
    full = floor_val + (plate_val - floor_val) * 1.0  # the plate where its ramp is 1
    for i in range(h):
        v = y0 + i
        na = 0
        for k in range(nmk):
            if mk_box[k, 1] <= v <= mk_box[k, 3]:
                act[na] = k
                na += 1
        i0, i1 = (0, w) if whole else _inner_span(Hinv, v, x0, w, inner)
        for part in range(2):
            p0, p1 = (0, i0) if part == 0 else (i1, w)
            for jj in range(p0, p1):
                j = np.uintp(jj)  # unsigned: no negative-index wrap, the loops vectorise
                u = x0 + jj
                # plate plane coordinates of this pixel (image -> plate homography)
                px = Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]
                py = Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]
                pw = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
                x = px / pw
                y = py / pw
                sd = max(abs(x), abs(y)) - half_width
                c = min(max(0.5 - sd * edge_scale, 0.0), 1.0)
                row[j] = floor_val + (plate_val - floor_val) * c
        for jj in range(i0, i1):
            row[np.uintp(jj)] = full
        for kk in range(na):  # the markers in order, each over its box's span of the row
            k = act[kk]
            m0, m1 = _span(mk_box[k, 0], mk_box[k, 2], x0, w)
            mx, my = mk_xy[k, 0], mk_xy[k, 1]
            for jj in range(m0, m1):
                j = np.uintp(jj)
                u = x0 + jj
                px = Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]
                py = Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]
                pw = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
                dx = px / pw - mx
                dy = py / pw - my
                dist = math.sqrt(dx * dx + dy * dy) - mk_r
                c = min(max(0.5 - dist * edge_scale, 0.0), 1.0)
                val = row[j]
                row[j] = val + (mk_val - val) * c
        if nk > 0 and ball_box[1] <= v <= ball_box[3]:
            b0, b1 = _span(ball_box[0], ball_box[2], x0, w)
            for jj in range(b0, b1):
                j = np.uintp(jj)
                u = x0 + jj
                acc[j] = 0.0
                rx[j] = ainv[0, 0] * u + ainv[0, 1] * v + ainv[0, 2]
                ry[j] = ainv[1, 0] * u + ainv[1, 1] * v + ainv[1, 2]
                rz[j] = ainv[2, 0] * u + ainv[2, 1] * v + ainv[2, 2]
                ra[j] = rx[j] * rx[j] + ry[j] * ry[j] + rz[j] * rz[j]
            for k in range(nk):
                # beyond a sample's outline box (1.5 px wider) its coverage ramp is 0
                if not sboxes[k, 1] <= v <= sboxes[k, 3]:
                    continue
                s0, s1 = _span(sboxes[k, 0], sboxes[k, 2], x0, w)
                s0, s1 = max(s0, b0), min(s1, b1)
                C = conics[k]
                c00, c01, c02 = C[0, 0], C[0, 1], C[0, 2]
                c10, c11, c12 = C[1, 0], C[1, 1], C[1, 2]
                c20, c21, c22 = C[2, 0], C[2, 1], C[2, 2]
                o0, o1, o2, o3 = oc[k, 0], oc[k, 1], oc[k, 2], oc[k, 3]
                e0, e1, e2 = centres[k, 0], centres[k, 1], centres[k, 2]
                for jj in range(s0, s1):
                    # an unsigned index: no negative-index wrap, so the loop vectorises
                    j = np.uintp(jj)
                    u = float(x0 + jj)
                    q0 = c00 * u + c01 * v + c02
                    q1 = c10 * u + c11 * v + c12
                    q2 = c20 * u + c21 * v + c22
                    f = u * q0 + v * q1 + q2
                    g = 2.0 * math.sqrt(q0 * q0 + q1 * q1)
                    # coverage from the signed distance f / g to the outline (negative in)
                    cr = min(max(0.5 - f / g, 0.0), 1.0)
                    c = cr if g > 0.0 else (1.0 if f < 0.0 else 0.0)
                    dxr, dyr, dzr, a = rx[j], ry[j], rz[j], ra[j]
                    b = dxr * o0 + dyr * o1 + dzr * o2
                    disc = max(b * b - a * o3, 0.0)
                    s = (-b - math.sqrt(disc)) / a
                    nx = cc[0] + s * dxr - e0
                    ny = cc[1] + s * dyr - e1
                    nz = cc[2] + s * dzr - e2
                    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
                    ndl = (nx * l0 + ny * l1 + nz * l2) / nn
                    shade = ball_peak * (ambient + diffuse * max(ndl, 0.0))
                    # c = 0 adds 0: the sum is that of the pixels the outline covers
                    acc[j] += c * (shade - row[j])
            for jj in range(b0, b1):
                j = np.uintp(jj)
                row[j] = row[j] + acc[j] / nk
        # the occluder's cover of this row (cy below, the same for every pixel of it)
        occ_row = occ[2] > occ[0] and min(v + 0.5, occ[3]) - max(v - 0.5, occ[1]) > 0.0
        if occ_row:
            for jj in range(w):
                u = x0 + jj
                val = row[jj]
                cx = min(u + 0.5, occ[2]) - max(u - 0.5, occ[0])
                cy = min(v + 0.5, occ[3]) - max(v - 0.5, occ[1])
                if cx > 0.0 and cy > 0.0:
                    row[jj] = val + (occ_val - val) * min(cx, 1.0) * min(cy, 1.0)
        nrow = noise[oy + v]  # the row's noise from column ox + x0 on
        base = ox + x0
        for jj in range(w):
            j = np.uintp(jj)
            val = row[j] * gain + sigma * nrow[np.uintp(base + jj)]
            r = math.floor(val + 0.5)
            r = min(max(r, 0.0), 255.0)
            out[i, j] = np.uint8(r)


@numba.njit(cache=True, fastmath=False, error_model="numpy")
def _kernel_into(
    canvas, boxes, Hinv, half_width, plate_val, floor_val, edge_scale,
    mk_xy, mk_r, mk_val, mk_box,
    conics, centres, rb, cc, ainv, light, ball_peak, ambient, diffuse, ball_box, sboxes,
    occ, occ_val, noise, oy, ox, sigma, gain, inner,
):  # pragma: no cover - compiled
    """:func:`_kernel` for several patches ``boxes`` ((n, 4): x0, y0, w, h px) of one frame,
    each drawn in place into ``canvas`` (the sensor, (height, width) uint8): the same
    pixels as each patch drawn alone and pasted there, in one call."""
    for k in range(boxes.shape[0]):
        x0, y0, w, h = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        _kernel(canvas[y0:y0 + h, x0:x0 + w], x0, y0, Hinv, half_width, plate_val,
                floor_val, edge_scale, mk_xy, mk_r, mk_val, mk_box, conics, centres, rb, cc,
                ainv, light, ball_peak, ambient, diffuse, ball_box, sboxes, occ, occ_val,
                noise, oy, ox, sigma, gain, inner)


@numba.njit(cache=True)
def _inv3(A):  # pragma: no cover - compiled
    """Inverse of a 3x3 matrix by its adjugate."""
    out = np.empty((3, 3))
    out[0, 0] = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    out[0, 1] = A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]
    out[0, 2] = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    out[1, 0] = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    out[1, 1] = A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]
    out[1, 2] = A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]
    out[2, 0] = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    out[2, 1] = A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]
    out[2, 2] = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    det = A[0, 0] * out[0, 0] + A[0, 1] * out[1, 0] + A[0, 2] * out[2, 0]
    return out / det


@numba.njit(cache=True)
def _mul_abt(A, B, out):  # pragma: no cover - compiled
    """``out = A @ B.T`` by explicit loops (no BLAS: small, quick to compile)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            acc = 0.0
            for m in range(A.shape[1]):
                acc += A[i, m] * B[j, m]
            out[i, j] = acc


@numba.njit(cache=True)
def _setup(M, H, markers_h, marker_radius, centres, rb):  # pragma: no cover - compiled
    """Per-frame geometry for the kernel.

    Returns the image-to-plate homography, the plate's px per m at its centre
    (``sqrt |det J|`` of H at the origin; the anti-aliasing ramp width), marker
    bounding boxes, and for each ball position the outline conic
    ``C = (M Q* M^T)^-1`` (sign: negative inside) with the union of the outlines'
    exact bounding boxes (from the dual conic's tangent lines u = const, v = const), and
    each outline's own box (``sboxes``, (n, 4): u0, v0, u1, v1, px; 1.5 px wider, as the
    union: the kernel's coverage ramp is 0 beyond it).
    """
    Hinv = _inv3(H)
    h22 = H[2, 2]
    j00 = (H[0, 0] * h22 - H[0, 2] * H[2, 0]) / h22**2
    j01 = (H[0, 1] * h22 - H[0, 2] * H[2, 1]) / h22**2
    j10 = (H[1, 0] * h22 - H[1, 2] * H[2, 0]) / h22**2
    j11 = (H[1, 1] * h22 - H[1, 2] * H[2, 1]) / h22**2
    edge_scale = math.sqrt(abs(j00 * j11 - j01 * j10))
    nm = markers_h.shape[0]
    mk_box = np.empty((nm, 4))
    rpx = marker_radius * edge_scale * 1.3 + 2.0
    for k in range(nm):
        x0 = H[0, 0] * markers_h[k, 0] + H[0, 1] * markers_h[k, 1] + H[0, 2]
        x1 = H[1, 0] * markers_h[k, 0] + H[1, 1] * markers_h[k, 1] + H[1, 2]
        x2 = H[2, 0] * markers_h[k, 0] + H[2, 1] * markers_h[k, 1] + H[2, 2]
        u = x0 / x2
        v = x1 / x2
        mk_box[k, 0] = u - rpx
        mk_box[k, 1] = v - rpx
        mk_box[k, 2] = u + rpx
        mk_box[k, 3] = v + rpx
    nk = centres.shape[0]
    conics = np.empty((nk, 3, 3))
    box = np.array([np.inf, np.inf, -np.inf, -np.inf])
    sboxes = np.empty((nk, 4))
    Q = np.empty((4, 4))
    MQ = np.empty((3, 4))
    D = np.empty((3, 3))
    for k in range(nk):
        for i in range(3):
            for j in range(3):
                Q[i, j] = centres[k, i] * centres[k, j] - (rb * rb if i == j else 0.0)
            Q[i, 3] = centres[k, i]
            Q[3, i] = centres[k, i]
        Q[3, 3] = 1.0
        # D = M Q M^T = (M Q^T) M^T, Q symmetric (the dual conic of
        # Camera.sphere_dual_conic, here without numpy's per-call overhead)
        _mul_abt(M, Q, MQ)
        _mul_abt(MQ, M, D)
        d22 = D[2, 2]
        for i in range(3):
            for j in range(3):
                D[i, j] /= d22
        C = _inv3(D)
        # sign: negative at the outline's centre (D[0, 2], D[1, 2])
        f = 0.0
        xc = (D[0, 2], D[1, 2], 1.0)
        for i in range(3):
            for j in range(3):
                f += xc[i] * C[i, j] * xc[j]
        # element by element: an array stored into a slice (``conics[k] = C``) brings
        # numba's shape-mismatch message into the kernel, ~20 s of compiling on a fresh
        # cache for a check that cannot fail here
        sign = -1.0 if f > 0 else 1.0
        for i in range(3):
            for j in range(3):
                conics[k, i, j] = sign * C[i, j]
        hu = math.sqrt(max(D[0, 2] ** 2 - D[0, 0], 0.0))
        hv = math.sqrt(max(D[1, 2] ** 2 - D[1, 1], 0.0))
        sboxes[k, 0] = D[0, 2] - hu - 1.5
        sboxes[k, 1] = D[1, 2] - hv - 1.5
        sboxes[k, 2] = D[0, 2] + hu + 1.5
        sboxes[k, 3] = D[1, 2] + hv + 1.5
        box[0] = min(box[0], sboxes[k, 0])
        box[1] = min(box[1], sboxes[k, 1])
        box[2] = max(box[2], sboxes[k, 2])
        box[3] = max(box[3], sboxes[k, 3])
    return Hinv, edge_scale, mk_box, conics, box, sboxes


@numba.njit(cache=True)
def _frame_geometry(M, a, b, has_ball, bx, by, bvx, bvy, exposure, rb, h, max_samples,
                    markers_h, marker_radius, light, ambient, diffuse):  # pragma: no cover
    """One frame's set-up for the grey kernel, in scalars: the plate rotation
    ``R = Ry(b) Rx(a)`` (eq. 11), the plate-to-image homography
    (:meth:`Renderer.plate_homography`), the ball's world centres over the exposure
    (:meth:`Renderer._ball_positions`: ``n`` samples for ~0.5 px steps of the image
    motion, at most ``max_samples``), :func:`_setup`'s outputs, the centres and the
    plate's Lambert shading relative to level."""
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = cb, sb * sa, sb * ca
    R[1, 0], R[1, 1], R[1, 2] = 0.0, ca, -sa
    R[2, 0], R[2, 1], R[2, 2] = -sb, cb * sa, cb * ca
    # H: plate (x, y, 1) -> pixels; the surface origin is R (0, 0, h) - (0, 0, h)
    o0, o1, o2 = R[0, 2] * h, R[1, 2] * h, R[2, 2] * h - h
    H = np.empty((3, 3))
    for i in range(3):
        for j in range(2):
            H[i, j] = M[i, 0] * R[0, j] + M[i, 1] * R[1, j] + M[i, 2] * R[2, j]
        H[i, 2] = M[i, 0] * o0 + M[i, 1] * o1 + M[i, 2] * o2 + M[i, 3]
    if has_ball:
        # the ball centre at plate (x, y): R (x, y, 0) + off, off = R (0, 0, rb + h) - h e_z
        f0, f1, f2 = R[0, 2] * (rb + h), R[1, 2] * (rb + h), R[2, 2] * (rb + h) - h
        n = 1
        travel = math.sqrt(bvx * bvx + bvy * bvy) * exposure
        if travel > 0.0:
            uv = np.empty((2, 2))
            for e in range(2):
                sgn = -0.5 if e == 0 else 0.5
                x = bx + sgn * bvx * exposure
                y = by + sgn * bvy * exposure
                w0 = R[0, 0] * x + R[0, 1] * y + f0
                w1 = R[1, 0] * x + R[1, 1] * y + f1
                w2 = R[2, 0] * x + R[2, 1] * y + f2
                q2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2 + M[2, 3]
                uv[e, 0] = (M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2 + M[0, 3]) / q2
                uv[e, 1] = (M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2 + M[1, 3]) / q2
            du, dv = uv[1, 0] - uv[0, 0], uv[1, 1] - uv[0, 1]
            px = math.sqrt(du * du + dv * dv)
            n = int(min(max(math.ceil(px / 0.5) + 1, 1), max_samples))
        centres = np.empty((max(n, 1), 3))
        for k in range(max(n, 1)):
            fk = (k + 0.5) / n - 0.5 if n > 1 else 0.0
            x = bx + fk * bvx * exposure
            y = by + fk * bvy * exposure
            centres[k, 0] = R[0, 0] * x + R[0, 1] * y + f0
            centres[k, 1] = R[1, 0] * x + R[1, 1] * y + f1
            centres[k, 2] = R[2, 0] * x + R[2, 1] * y + f2
    else:
        centres = np.empty((0, 3))
        rb = 0.0
    Hinv, edge_scale, mk_box, conics, box, sboxes = _setup(M, H, markers_h, marker_radius,
                                                          centres, rb)
    ndl = R[0, 2] * light[0] + R[1, 2] * light[1] + R[2, 2] * light[2]
    ls = (ambient + diffuse * max(ndl, 0.0)) / (ambient + diffuse * light[2])
    return Hinv, edge_scale, mk_box, conics, box, sboxes, centres, ls


_F64 = np.dtype(np.float64)


def _pair(x) -> list[float]:
    """``np.asarray(x, dtype=float).reshape(2).tolist()``, without the copy for a float
    (2,) array (a frame's tilt, ball position and velocity)."""
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == (2,):
        return x.tolist()
    return np.asarray(x, dtype=float).reshape(2).tolist()


class Renderer:
    """Renders 8-bit grey frames of the plate, markers and ball as ``camera`` sees them.

    Parameters
    ----------
    camera : Camera
        Pinhole camera (no lens distortion).
    params : RigParams
        Uses ``ball.radius``, ``plate.half_width``, ``plate.surface_offset``,
        ``camera.noise_sigma`` (grey levels) and ``camera.exposure`` (s, motion blur).
    seed : int
        Seed of the renderer's one random generator (noise bank and per-frame
        noise offsets): the same seed and calls give the same frames.
    style : RenderStyle
        Appearance of the scene.
    max_blur_samples : int
        Most sub-exposure ball positions averaged for motion blur.

    scene : ballplate.vision.scene.Scene, optional
        A scene for real conditions (colour, point light and shadow, highlight,
        uneven light, flicker, lens distortion of ``camera``, a distractor,
        fresh noise): see :mod:`ballplate.vision.scene`.  None: the grey default
        (``style``), bit-identical to earlier versions.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> p = RigParams()
    >>> cam = Camera.from_params(p)
    >>> img = Renderer(cam, p, seed=0).render((0.0, 0.0), (0.05, -0.03))  # ball at (50, -30) mm
    >>> img.shape, img.dtype
    ((480, 640), dtype('uint8'))
    >>> int(img[372, 347]) - int(img[100, 300]) > 100   # bright ball on the grey plate
    True

    A region of interest is the same crop of the full frame (same seed, same noise):

    >>> patch = Renderer(cam, p, seed=0).render((0.0, 0.0), (0.05, -0.03),
    ...                                         roi=(316, 340, 64, 64))   # (u0, v0, w, h), px
    >>> np.array_equal(patch, img[340:404, 316:380])
    True

    A colour scene: an orange ball on a grey plate, BGR:

    >>> from ballplate.vision.scene import SCENES
    >>> bgr = Renderer(cam, p, seed=0, scene=SCENES["orange_on_grey"]).render((0, 0), (0.05, -0.03))
    >>> bgr.shape, bgr[372, 347].tolist(), bgr[100, 300].tolist()   # ball, plate (B, G, R)
    ((480, 640, 3), [...], [...])
    """

    # each blur sample's outline tested on its own box (False: on the union of them, the
    # reference the tests compare with; the same pixels)
    _sample_boxes = True
    # the frame's geometry (plate pose, homography, blur samples) in one compiled call
    # (False: in numpy, the reference the tests compare with; the same pixels)
    _compiled_geometry = True
    # pixels well inside the plate's edge drawn without their plate coordinates (False:
    # every pixel's computed, the reference the tests compare with; the same pixels)
    _inner_plate = True
    # frames whose noise offsets are drawn at once (1: one frame's at a time, the reference
    # the tests compare with; the same frames), see _OFFSET_BLOCK
    _offset_block = _OFFSET_BLOCK

    def __init__(
        self,
        camera: Camera,
        params,
        seed: int = 0,
        style: RenderStyle | None = None,
        max_blur_samples: int = 16,
        scene=None,
    ) -> None:
        if camera.dist is not None and scene is None:
            raise CameraModelError("the grey default renderer draws pinhole cameras only (dist "
                                   "must be None); give a scene to draw lens distortion")
        self.scene = scene
        self.camera = camera
        self.params = params
        self.style = style or RenderStyle()
        self.rng = np.random.default_rng(seed)
        self.sigma = float(params.camera.noise_sigma)
        self.max_blur_samples = int(max_blur_samples)
        H, W = camera.height, camera.width
        self._noise = self.rng.standard_normal((H + _NOISE_PAD, W + _NOISE_PAD)).astype(
            np.float32
        )
        L = np.asarray(self.style.light, dtype=float)
        self._light = L / np.linalg.norm(L)
        self._ainv = np.ascontiguousarray(np.linalg.inv(camera.M[:, :3]) * camera.front)
        self._cc = camera.centre
        self._no_centres = np.zeros((0, 3))
        self._markers_h = np.column_stack([MARKERS_PLATE, np.ones(len(MARKERS_PLATE))])
        self._offsets: list[int] = []  # noise offsets drawn ahead, the next frame's last
        self._offsets_rng = self.rng  # the generator they were drawn from
        self._exposure = float(params.camera.exposure)  # s
        self._surface_offset = float(params.plate.surface_offset)  # m
        self._half_width = float(params.plate.half_width)  # m

    def set_camera(self, camera: Camera) -> None:
        """Render with ``camera`` from now on (e.g. a simulated knock of the camera);
        the noise bank and the random stream go on."""
        if camera.dist is not None:
            raise CameraModelError("the renderer draws pinhole cameras only (dist must be None)")
        if camera.shape != self.camera.shape:
            raise CameraModelError(f"camera image {camera.shape} differs from {self.camera.shape}")
        self.camera = camera
        self._ainv = np.ascontiguousarray(np.linalg.inv(camera.M[:, :3]) * camera.front)
        self._cc = camera.centre

    # ---- geometry helpers ----------------------------------------------------
    def plate_homography(self, tilt) -> np.ndarray:
        """3x3 homography from plate-surface coordinates (x, y, 1), m, to pixels."""
        return self._homography(plate_rotation(np.asarray(tilt, dtype=float).reshape(2)))

    def _homography(self, R: np.ndarray) -> np.ndarray:
        """:meth:`plate_homography` for the plate rotation ``R`` (eq. 11) already at hand."""
        h = float(self.params.plate.surface_offset)
        origin = R[:, 2] * h
        origin[2] -= h
        A = self.camera.M[:, :3]
        H = np.empty((3, 3))
        H[:, :2] = A @ R[:, :2]
        H[:, 2] = A @ origin + self.camera.M[:, 3]
        return H

    def marker_pixels(self, tilt) -> np.ndarray:
        """Image positions (9, 2), px, of the markers' centres (Table 1 order)."""
        x = self._markers_h @ self.plate_homography(tilt).T
        return x[:, :2] / x[:, 2:3]

    def marker_world(self, tilt) -> np.ndarray:
        """World positions (9, 3), m, of the markers' centres at a tilt (eq. 11)."""
        p = np.column_stack([MARKERS_PLATE, np.zeros(len(MARKERS_PLATE))])
        return plate_to_world(self.params, np.asarray(tilt, float), p)

    def _ball_positions(self, R, ball_pos, ball_vel) -> np.ndarray:
        """World centres (n, 3) of the ball over the exposure (n = 1 without blur)."""
        pos = np.asarray(ball_pos, dtype=float).reshape(2)
        vel = np.asarray(ball_vel, dtype=float).reshape(2)
        exposure = float(self.params.camera.exposure)
        h = float(self.params.plate.surface_offset)
        off = R[:, 2] * (float(self.params.ball.radius) + h)
        off[2] -= h

        def centre(p):  # plate (x, y) of the ball -> world centre, eq. 11
            return p @ R[:, :2].T + off

        travel = float(vel @ vel) ** 0.5 * exposure
        if travel <= 0.0:
            return centre(pos[None, :])
        ends = self.camera.project(centre(np.stack([pos - vel * exposure / 2,
                                                    pos + vel * exposure / 2])))
        px = float(np.linalg.norm(ends[1] - ends[0]))
        n = int(min(max(math.ceil(px / 0.5) + 1, 1), self.max_blur_samples))
        if n <= 1:
            return centre(pos[None, :])
        f = (np.arange(n) + 0.5) / n - 0.5
        return centre(pos + f[:, None] * vel * exposure)

    # ---- rendering -------------------------------------------------------------
    def render(
        self,
        tilt,
        ball_pos=None,
        *,
        ball_vel=(0.0, 0.0),
        lighting: float = 1.0,
        occluder=None,
        roi=None,
        t: float | None = None,
    ) -> np.ndarray:
        """Render one frame (or its region of interest).

        Parameters
        ----------
        tilt : array_like
            (alpha, beta) plate angles, rad.
        ball_pos : array_like or None
            (x, y) ball position in the plate frame, m; None draws no ball
            (a calibration frame of the markers).
        ball_vel : array_like
            (vx, vy) ball velocity, m/s, for motion blur over the exposure
            (centred on ``ball_pos`` at mid-exposure).
        lighting : float
            Global lighting gain (1 nominal; 0.7-1.3 for +-30 %).
        occluder : tuple or None
            ``(u0, v0, u1, v1)`` px, a dark rectangle drawn over everything.
        roi : tuple or None
            ``(x0, y0, w, h)`` px: render only that patch of the sensor; it is
            pixel-identical to the same crop of the full frame (same noise draw).

        t : float, optional
            Capture time, s: the scene's brightness change during a run
            (``Scene.flicker``); ignored without a scene.

        Returns
        -------
        numpy.ndarray
            uint8 image, (height, width) or (h, w) of the ROI; with a colour
            scene BGR, (height, width, 3).
        """
        if self.scene is not None:
            return self._render_scene(tilt, ball_pos, ball_vel, lighting, occluder, roi, t)
        return self._render_grey(tilt, ball_pos, ball_vel, lighting, occluder, [roi])[0]

    def render_windows(self, tilt, ball_pos=None, *, rois, ball_vel=(0.0, 0.0),
                       lighting: float = 1.0, occluder=None, t: float | None = None,
                       ) -> list[np.ndarray]:
        """Several patches of one frame: each the same pixels as that crop of :meth:`render`'s
        full frame (one noise draw for them all, as one frame).

        ``rois``: ``(x0, y0, w, h)`` px each, inside the sensor; the other arguments as
        :meth:`render`'s.  With a :class:`~ballplate.vision.scene.Scene` the full frame is
        rendered and cropped.

        Examples
        --------
        >>> from ballplate.model.params import RigParams
        >>> from ballplate.vision.camera import Camera
        >>> p = RigParams()
        >>> a = Renderer(Camera.from_params(p), p, seed=1)
        >>> b = Renderer(Camera.from_params(p), p, seed=1)
        >>> full = a.render((0.01, 0.0), (0.02, 0.0))
        >>> ball, corner = b.render_windows((0.01, 0.0), (0.02, 0.0),
        ...                                 rois=[(330, 220, 64, 64), (0, 0, 40, 30)])
        >>> bool((ball == full[220:284, 330:394]).all()), bool((corner == full[:30, :40]).all())
        (True, True)
        """
        return self.painter(tilt, ball_pos, ball_vel=ball_vel, lighting=lighting,
                            occluder=occluder, t=t)(rois)

    def painter(self, tilt, ball_pos=None, *, ball_vel=(0.0, 0.0), lighting: float = 1.0,
                occluder=None, t: float | None = None) -> Callable[..., list[np.ndarray]]:
        """One frame set up (its geometry and its noise draw), its patches drawn on demand.

        Returns ``paint(rois) -> list of numpy.ndarray``: the patches ``(x0, y0, w, h)``
        px of this one frame, each the same pixels as that crop of :meth:`render`'s full
        frame, however many calls and whenever they come (the frame's set-up is held:
        a later :meth:`set_camera` or frame does not change it).  :meth:`render_windows`
        is ``painter(...)(rois)``; the arguments are :meth:`render`'s.  With a
        :class:`~ballplate.vision.scene.Scene` the full frame is rendered at once and
        cropped.

        The grey renderer's ``paint`` also has ``paint.into(canvas, rois, checked=False)``:
        the patches drawn in place into ``canvas`` (a sensor-sized uint8 array, returned),
        the same pixels as ``paint(rois)`` pasted at their places, in one compiled call
        (no patch arrays; the drift watch's marker squares, ~30 us less a check).

        Examples
        --------
        >>> from ballplate.model.params import RigParams
        >>> from ballplate.vision.camera import Camera
        >>> p = RigParams()
        >>> a = Renderer(Camera.from_params(p), p, seed=1)
        >>> b = Renderer(Camera.from_params(p), p, seed=1)
        >>> full = a.render((0.01, 0.0), (0.02, 0.0))
        >>> paint = b.painter((0.01, 0.0), (0.02, 0.0))
        >>> ball, = paint([(330, 220, 64, 64)])            # now
        >>> corner, = paint([(0, 0, 40, 30)])              # later: the same frame
        >>> bool((ball == full[220:284, 330:394]).all()), bool((corner == full[:30, :40]).all())
        (True, True)
        >>> canvas = paint.into(np.zeros((480, 640), np.uint8), [(0, 0, 40, 30)])
        >>> bool((canvas[:30, :40] == corner).all()), int(canvas[30:].max())
        (True, 0)
        """
        if self.scene is not None:
            full = self._render_scene(tilt, ball_pos, ball_vel, lighting, occluder, None, t)

            def crop(rois, checked: bool = False) -> list[np.ndarray]:
                out = []
                for r in rois:
                    x0, y0, w, h = (int(v) for v in r)
                    out.append(full[y0:y0 + h, x0:x0 + w].copy())
                return out

            return crop
        return self._grey_painter(tilt, ball_pos, ball_vel, lighting, occluder)

    def _render_grey(self, tilt, ball_pos, ball_vel, lighting, occluder, rois) -> list:
        """The grey renderer: one scene set-up and noise draw, one kernel call per roi
        (the rois checked first: a refused one draws no noise); the painter's ``paint``
        without the painter (no closures made)."""
        boxes = [self.roi_box(roi) for roi in rois]
        args = self._grey_frame(tilt, ball_pos, ball_vel, lighting, occluder)
        outs = []
        for x0, y0, w, h in boxes:
            out = np.empty((h, w), dtype=np.uint8)
            _kernel(out, x0, y0, *args)
            outs.append(out)
        return outs

    def roi_box(self, roi) -> tuple[int, int, int, int]:
        """``(x0, y0, w, h)`` px of a roi (None: the whole sensor); ValueError unless it lies
        inside the sensor.

        >>> from ballplate.model.params import RigParams
        >>> from ballplate.vision.camera import Camera
        >>> p = RigParams()
        >>> Renderer(Camera.from_params(p), p).roi_box((600.0, 400, 40, 80))
        (600, 400, 40, 80)
        """
        width, height = self.camera.width, self.camera.height
        if roi is None:
            return 0, 0, width, height
        x0, y0, w, h = map(int, roi)
        if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > width or y0 + h > height:
            raise ValueError(f"roi {tuple(roi)} must lie inside the {width}x{height} sensor")
        return x0, y0, w, h

    def _grey_painter(self, tilt, ball_pos, ball_vel, lighting, occluder):
        """The grey renderer's frame set-up (one noise draw); ``paint(rois)`` draws its
        patches, one kernel call per roi, from what is held here."""
        cam = self.camera
        args = self._grey_frame(tilt, ball_pos, ball_vel, lighting, occluder)
        box = self.roi_box

        def paint(rois, checked: bool = False) -> list[np.ndarray]:
            outs = []
            for roi in rois:
                x0, y0, w, h = roi if checked else box(roi)
                out = np.empty((h, w), dtype=np.uint8)
                _kernel(out, x0, y0, *args)
                outs.append(out)
            return outs

        shape = (cam.height, cam.width)

        def into(canvas: np.ndarray, rois, checked: bool = False) -> np.ndarray:
            # the patches drawn in place, one compiled call (no patch arrays, no pasting)
            if canvas.shape != shape or canvas.dtype != np.uint8:
                raise ValueError(f"canvas must be uint8 {shape}, not {canvas.dtype} "
                                 f"{canvas.shape}")
            boxes = np.array(rois if checked else [box(r) for r in rois],
                             np.int64).reshape(-1, 4)
            _kernel_into(canvas, boxes, *args)
            return canvas

        paint.into = into
        return paint

    def _grey_frame(self, tilt, ball_pos, ball_vel, lighting, occluder) -> tuple:
        """One grey frame's set-up (its noise offsets drawn): the arguments of
        :func:`_kernel` after a patch's place."""
        cam = self.camera
        offs = self._offsets
        if self._offsets_rng is not self.rng:  # a generator assigned since: start afresh
            offs.clear()
            self._offsets_rng = self.rng
        if not offs:  # the next frames' noise offsets (oy, ox), drawn in one block
            offs.extend(reversed(self.rng.integers(0, _NOISE_PAD,
                                                   size=2 * self._offset_block).tolist()))
        oy, ox = offs.pop(), offs.pop()
        st = self.style
        rb = 0.0 if ball_pos is None else float(self.params.ball.radius)
        if self._compiled_geometry:  # the frame's geometry in one compiled call
            a, b = _pair(tilt)
            bx, by = (0.0, 0.0) if ball_pos is None else _pair(ball_pos)
            bvx, bvy = _pair(ball_vel)
            Hinv, edge_scale, mk_box, conics, ball_box, sboxes, centres, ls = _frame_geometry(
                cam.M, a, b, ball_pos is not None, bx, by, bvx, bvy, self._exposure, rb,
                self._surface_offset, self.max_blur_samples, self._markers_h, st.marker_radius,
                self._light, st.ambient, st.diffuse)
        else:  # the reference: numpy geometry (the same up to round-off)
            R = plate_rotation(np.asarray(tilt, dtype=float).reshape(2))  # eq. 11
            H = self._homography(R)
            centres = (self._no_centres if ball_pos is None
                       else self._ball_positions(R, ball_pos, ball_vel))
            Hinv, edge_scale, mk_box, conics, ball_box, sboxes = _setup(
                cam.M, H, self._markers_h, st.marker_radius, np.ascontiguousarray(centres), rb
            )
            # plate shading: Lambert on its normal, relative to level
            ls = (st.ambient + st.diffuse * max(float(R[:, 2] @ self._light), 0.0)) / (
                st.ambient + st.diffuse * self._light[2]
            )
        if not self._sample_boxes:  # the reference: every sample tested on the union box
            sboxes = np.tile(ball_box, (len(sboxes), 1))
        occ = _NO_OCCLUDER if occluder is None else np.asarray(occluder, float).reshape(4)
        hw = self._half_width
        centres = np.ascontiguousarray(centres)
        # a pixel's worth of the edge ramp inside the plate's edge: within it, no division
        inner = hw - 1.0 / edge_scale if self._inner_plate and edge_scale > 0.0 else 0.0
        # what the kernel reads after the patch's place, held (the camera may change later)
        return (Hinv, hw, st.plate_grey * ls, st.floor_grey, edge_scale,
                _MARKERS_C, st.marker_radius, st.marker_grey * ls,
                mk_box, conics, centres, rb, self._cc, self._ainv,
                self._light, st.ball_grey, st.ambient, st.diffuse, ball_box, sboxes,
                occ, st.occluder_grey, self._noise, oy, ox, self.sigma, float(lighting),
                inner)

    def _render_scene(self, tilt, ball_pos, ball_vel, lighting, occluder, roi, t):
        """:meth:`Renderer.render` with a :class:`~ballplate.vision.scene.Scene`."""
        cam, sc, p = self.camera, self.scene, self.params
        nch = 3 if sc.colour else 1
        if roi is None:
            x0, y0, w, h = 0, 0, cam.width, cam.height
        else:
            x0, y0, w, h = (int(r) for r in roi)
            if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > cam.width or y0 + h > cam.height:
                raise ValueError(
                    f"roi {tuple(roi)} must lie inside the {cam.width}x{cam.height} sensor")
        sigma = float(p.camera.noise_sigma if sc.noise_sigma is None else sc.noise_sigma)
        if sc.fresh_noise:
            fnoise = self.rng.standard_normal((h, w, nch), dtype=np.float32)
            oy = ox = np.zeros(nch, np.int64)
        else:
            fnoise = _NO_NOISE
            offs = self.rng.integers(0, _NOISE_PAD, size=(2, nch))
            oy, ox = offs[0].astype(np.int64), offs[1].astype(np.int64)

        def col(bgr):
            c = np.asarray(bgr, float)
            return c if sc.colour else np.array([0.114 * c[0] + 0.587 * c[1] + 0.299 * c[2]])

        tilt = np.asarray(tilt, dtype=float).reshape(2)
        R = plate_rotation(tilt)  # eq. 11
        H = self._homography(R)
        hoff = float(p.plate.surface_offset)
        porg = R[:, 2] * hoff
        porg[2] -= hoff
        rb = float(p.ball.radius)
        if ball_pos is not None:
            vel = ball_vel if sc.motion_blur else (0.0, 0.0)
            centres = self._ball_positions(R, ball_pos, vel)
        else:
            centres, rb = self._no_centres, 0.0
        markers = self._markers_h if sc.markers else self._markers_h[:0]
        Hinv, edge_scale, mk_box, conics, ball_box, _ = _setup(
            cam.M, H, markers, self.style.marker_radius, np.ascontiguousarray(centres), rb)
        lpos = np.asarray(sc.light_pos, float)
        # plate_bgr is the level plate's colour at its centre under this light
        l0 = lpos - np.array([0.0, 0.0, 0.0])
        level = 1.0 / (sc.ambient + sc.diffuse * max(l0[2] / np.linalg.norm(l0), 0.0))
        bnorm = 1.0 / (sc.ambient + sc.diffuse)

        def plate_box(xy, r):  # image box (pinhole px) of a disc on the plate
            a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            q = np.column_stack([xy[0] + r * np.cos(a), xy[1] + r * np.sin(a), np.ones(16)]) @ H.T
            q = q[:, :2] / q[:, 2:3]
            return np.array([*(q.min(axis=0) - 2.0), *(q.max(axis=0) + 2.0)])

        empty = np.array([np.inf, np.inf, -np.inf, -np.inf])
        ds_xy = np.zeros(2) if sc.distractor_xy is None else np.asarray(sc.distractor_xy, float)
        ds_box = empty if sc.distractor_xy is None else plate_box(ds_xy, sc.distractor_radius)
        cb = centres[len(centres) // 2] if len(centres) else np.zeros(3)
        sh_box = empty
        if sc.shadow > 0 and len(centres):
            n = R[:, 2]
            den = float(n @ (cb - lpos))
            if abs(den) > 1e-12:  # shadow centre: the ray light -> ball meets the plate plane
                s = float(n @ (porg - lpos)) / den
                S = lpos + s * (cb - lpos)
                xy = R[:, :2].T @ (S - porg)
                cos = abs(den) / np.linalg.norm(cb - lpos)
                sh_box = plate_box(xy, rb * s / max(cos, 0.2) + 2 * sc.shadow_soft
                                   + float(np.linalg.norm(centres[-1] - centres[0])))
        occ = np.zeros(4) if occluder is None else np.asarray(occluder, dtype=float).reshape(4)
        has_dist = cam.dist is not None
        K = cam.K if has_dist else np.eye(3)
        Kinv = np.linalg.inv(K)
        dist = cam.dist if has_dist else np.zeros(5)
        out = np.empty((h, w, nch), dtype=np.uint8)
        st = self.style
        _scene_kernel(
            out, x0, y0, has_dist, Kinv, K, dist, Hinv, float(p.plate.half_width), edge_scale,
            np.ascontiguousarray(R), porg, col(sc.plate_bgr), col(sc.floor_bgr), col(sc.marker_bgr),
            np.ascontiguousarray(MARKERS_PLATE[: len(markers)]), st.marker_radius, mk_box,
            ds_xy, float(sc.distractor_radius), col(sc.distractor_bgr), ds_box,
            conics, np.ascontiguousarray(centres), rb, self._cc, self._ainv, lpos, col(sc.ball_bgr),
            float(sc.ambient), float(sc.diffuse), float(sc.specular), float(sc.shininess), ball_box,
            float(sc.shadow), float(sc.shadow_soft), sh_box, np.ascontiguousarray(cb), occ,
            col((st.occluder_grey,) * 3), (cam.width - 1) / 2, (cam.height - 1) / 2,
            1.0 / ((cam.width / 2) ** 2 + (cam.height / 2) ** 2), float(sc.uneven),
            bool(sc.fresh_noise), self._noise, oy, ox, fnoise, sigma,
            float(lighting) * sc.gain(t), level, bnorm,
        )
        return out if sc.colour else out[:, :, 0]

    def render_markers(self, tilt, **kwargs) -> np.ndarray:
        """A calibration frame: the plate and its 9 markers at a tilt, no ball."""
        return self.render(tilt, None, **kwargs)


# ==== scenes: colour, light and shadow, lens, distractors (ballplate.vision.scene) ===========
@numba.njit(cache=True, fastmath=False)
def _scene_kernel(
    out, x0, y0, has_dist, Kinv, K, dist, Hinv, half_width, edge_scale, Rp, porg,
    plate_col, floor_col, mk_col, mk_xy, mk_r, mk_box, ds_xy, ds_r, ds_col, ds_box,
    conics, centres, rb, cc, ainv, lpos, ball_col, ambient, diffuse, spec, shin, ball_box,
    shadow, soft, sh_box, cb, occ, occ_col, uc, vc, inv_r2, uneven,
    fresh, bank, oy, ox, fnoise, sigma, gain, level, bnorm,
):  # pragma: no cover - compiled
    h, w, nch = out.shape
    nk = conics.shape[0]
    nmk = mk_xy.shape[0]
    val = np.empty(nch)
    acc = np.empty(nch)
    for i in range(h):
        vo = y0 + i
        for j in range(w):
            uo = x0 + j
            u = float(uo)
            v = float(vo)
            if has_dist:  # the ideal (pinhole) pixel seen at (uo, vo): undistort, fixed point
                xd = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
                yd = Kinv[1, 1] * v + Kinv[1, 2]
                xx, yy = xd, yd
                for _ in range(12):
                    r2 = xx * xx + yy * yy
                    rad = 1.0 + dist[0] * r2 + dist[1] * r2 * r2 + dist[4] * r2 * r2 * r2
                    dx = 2.0 * dist[2] * xx * yy + dist[3] * (r2 + 2.0 * xx * xx)
                    dy = dist[2] * (r2 + 2.0 * yy * yy) + 2.0 * dist[3] * xx * yy
                    xx = (xd - dx) / rad
                    yy = (yd - dy) / rad
                u = K[0, 0] * xx + K[0, 1] * yy + K[0, 2]
                v = K[1, 1] * yy + K[1, 2]
            px = Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]
            py = Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]
            pw = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
            x = px / pw
            y = py / pw
            # plate point in the world; Lambert of the point light on the plate normal
            wx = Rp[0, 0] * x + Rp[0, 1] * y + porg[0]
            wy = Rp[1, 0] * x + Rp[1, 1] * y + porg[1]
            wz = Rp[2, 0] * x + Rp[2, 1] * y + porg[2]
            lx, ly, lz = lpos[0] - wx, lpos[1] - wy, lpos[2] - wz
            ln = math.sqrt(lx * lx + ly * ly + lz * lz)
            ndl = (Rp[0, 2] * lx + Rp[1, 2] * ly + Rp[2, 2] * lz) / ln
            direct = diffuse * max(ndl, 0.0)
            if shadow > 0.0 and sh_box[0] <= u <= sh_box[2] and sh_box[1] <= v <= sh_box[3]:
                qx, qy, qz = cb[0] - wx, cb[1] - wy, cb[2] - wz
                t = (qx * lx + qy * ly + qz * lz) / ln
                if t > 0.0:
                    perp = math.sqrt(max(qx * qx + qy * qy + qz * qz - t * t, 0.0)) - rb
                    cs = min(max(0.5 - perp / soft, 0.0), 1.0)
                    direct *= 1.0 - shadow * cs
            light = (ambient + direct) * level
            sd = max(abs(x), abs(y)) - half_width
            c = min(max(0.5 - sd * edge_scale, 0.0), 1.0)
            for ch in range(nch):
                val[ch] = floor_col[ch] + (plate_col[ch] * light - floor_col[ch]) * c
            for k in range(nmk):
                if mk_box[k, 0] <= u <= mk_box[k, 2] and mk_box[k, 1] <= v <= mk_box[k, 3]:
                    dxm = x - mk_xy[k, 0]
                    dym = y - mk_xy[k, 1]
                    c = min(max(0.5 - (math.sqrt(dxm * dxm + dym * dym) - mk_r) * edge_scale,
                                0.0), 1.0)
                    for ch in range(nch):
                        val[ch] += (mk_col[ch] * light - val[ch]) * c
            if ds_box[0] <= u <= ds_box[2] and ds_box[1] <= v <= ds_box[3]:
                dxm = x - ds_xy[0]
                dym = y - ds_xy[1]
                c = min(max(0.5 - (math.sqrt(dxm * dxm + dym * dym) - ds_r) * edge_scale,
                            0.0), 1.0)
                for ch in range(nch):
                    val[ch] += (ds_col[ch] * light - val[ch]) * c
            if nk > 0 and ball_box[0] <= u <= ball_box[2] and ball_box[1] <= v <= ball_box[3]:
                for ch in range(nch):
                    acc[ch] = 0.0
                dxr = ainv[0, 0] * u + ainv[0, 1] * v + ainv[0, 2]
                dyr = ainv[1, 0] * u + ainv[1, 1] * v + ainv[1, 2]
                dzr = ainv[2, 0] * u + ainv[2, 1] * v + ainv[2, 2]
                for k in range(nk):
                    C = conics[k]
                    q0 = C[0, 0] * u + C[0, 1] * v + C[0, 2]
                    q1 = C[1, 0] * u + C[1, 1] * v + C[1, 2]
                    q2 = C[2, 0] * u + C[2, 1] * v + C[2, 2]
                    f = u * q0 + v * q1 + q2
                    g = 2.0 * math.sqrt(q0 * q0 + q1 * q1)
                    if g > 0.0:
                        c = min(max(0.5 - f / g, 0.0), 1.0)
                    else:
                        c = 1.0 if f < 0.0 else 0.0
                    if c > 0.0:
                        ocx = cc[0] - centres[k, 0]
                        ocy = cc[1] - centres[k, 1]
                        ocz = cc[2] - centres[k, 2]
                        a = dxr * dxr + dyr * dyr + dzr * dzr
                        b = dxr * ocx + dyr * ocy + dzr * ocz
                        cq = ocx * ocx + ocy * ocy + ocz * ocz - rb * rb
                        s = (-b - math.sqrt(max(b * b - a * cq, 0.0))) / a
                        sx, sy, sz = cc[0] + s * dxr, cc[1] + s * dyr, cc[2] + s * dzr
                        nx, ny, nz = sx - centres[k, 0], sy - centres[k, 1], sz - centres[k, 2]
                        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
                        lx, ly, lz = lpos[0] - sx, lpos[1] - sy, lpos[2] - sz
                        ln = math.sqrt(lx * lx + ly * ly + lz * lz)
                        ndl = (nx * lx + ny * ly + nz * lz) / (nn * ln)
                        shade = (ambient + diffuse * max(ndl, 0.0)) * bnorm
                        hl = 0.0
                        if spec > 0.0 and ndl > 0.0:  # Blinn-Phong: half vector of light, view
                            vx, vy, vz = cc[0] - sx, cc[1] - sy, cc[2] - sz
                            vn = math.sqrt(vx * vx + vy * vy + vz * vz)
                            hx, hy, hz = lx / ln + vx / vn, ly / ln + vy / vn, lz / ln + vz / vn
                            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                            ndh = (nx * hx + ny * hy + nz * hz) / (nn * hn)
                            if ndh > 0.0:
                                hl = spec * ndh**shin
                        for ch in range(nch):
                            acc[ch] += c * (ball_col[ch] * shade + hl - val[ch])
                for ch in range(nch):
                    val[ch] += acc[ch] / nk
            if occ[2] > occ[0]:
                cx = min(uo + 0.5, occ[2]) - max(uo - 0.5, occ[0])
                cy = min(vo + 0.5, occ[3]) - max(vo - 0.5, occ[1])
                if cx > 0.0 and cy > 0.0:
                    for ch in range(nch):
                        val[ch] += (occ_col[ch] - val[ch]) * min(cx, 1.0) * min(cy, 1.0)
            gg = gain
            if uneven > 0.0:
                du = uo - uc
                dv = vo - vc
                gg *= 1.0 - uneven * (du * du + dv * dv) * inv_r2
            for ch in range(nch):
                if fresh:
                    nz_ = fnoise[i, j, ch]
                else:
                    nz_ = bank[oy[ch] + vo, ox[ch] + uo]
                r = math.floor(val[ch] * gg + sigma * nz_ + 0.5)
                if r < 0.0:
                    r = 0.0
                elif r > 255.0:
                    r = 255.0
                out[i, j, ch] = np.uint8(r)


_NO_NOISE = np.zeros((1, 1, 1), np.float32)
