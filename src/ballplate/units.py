"""Unit conversions at the edges of the toolkit, in one place.

Everything inside ``ballplate`` is SI (m, rad, s, V, kg).  Millimetres,
degrees and pixels appear only in the CLI, in files meant for people and in
reports; they are converted here and nowhere else.
"""

from __future__ import annotations

import math

import numpy as np

MM_PER_M = 1000.0
"""Millimetres per metre: multiply SI lengths by it for people."""
MS_PER_S = 1000.0
"""Milliseconds per second."""
DEG_PER_RAD = 180.0 / math.pi
"""Degrees per radian."""


def mm_to_m(value_mm):
    """Millimetres to metres (scalars or arrays)."""
    return np.asarray(value_mm, dtype=float) / MM_PER_M if not _is_scalar(value_mm) else float(
        value_mm
    ) / MM_PER_M


def m_to_mm(value_m):
    """Metres to millimetres (scalars or arrays)."""
    return np.asarray(value_m, dtype=float) * MM_PER_M if not _is_scalar(value_m) else float(
        value_m
    ) * MM_PER_M


def deg_to_rad(value_deg):
    """Degrees to radians (scalars or arrays)."""
    return np.deg2rad(value_deg) if not _is_scalar(value_deg) else math.radians(value_deg)


def rad_to_deg(value_rad):
    """Radians to degrees (scalars or arrays)."""
    return np.rad2deg(value_rad) if not _is_scalar(value_rad) else math.degrees(value_rad)


def s_to_ms(value_s):
    """Seconds to milliseconds (scalars or arrays)."""
    return np.asarray(value_s, dtype=float) * MS_PER_S if not _is_scalar(value_s) else float(
        value_s
    ) * MS_PER_S


def ms_to_s(value_ms):
    """Milliseconds to seconds (scalars or arrays)."""
    return np.asarray(value_ms, dtype=float) / MS_PER_S if not _is_scalar(value_ms) else float(
        value_ms
    ) / MS_PER_S


def projection_mm_to_m(M_mm):
    """Convert a 3x4 projection matrix acting on millimetres to one acting on metres.

    ``u ~ M_mm @ [X_mm, Y_mm, Z_mm, 1]``.  Since ``X_mm = 1000 X_m`` the first
    three columns scale by 1000; the last column, and so ``m34 = 1``, stay.
    """
    M = np.array(M_mm, dtype=float, copy=True)
    M[:, :3] *= MM_PER_M
    return M


def projection_m_to_mm(M_m):
    """Inverse of :func:`projection_mm_to_m`."""
    M = np.array(M_m, dtype=float, copy=True)
    M[:, :3] /= MM_PER_M
    return M


def _is_scalar(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)
