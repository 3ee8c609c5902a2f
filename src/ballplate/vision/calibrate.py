"""Camera calibration by linear DLT (paper sec. 2, eq. 7-10), pure numpy.

* :func:`dlt` -- the projection matrix M (m34 = 1) from n >= 6 correspondences
  ``(u, v) <-> (X, Y, Z)``.  ``normalise=False`` is the paper's method exactly:
  the 2n x 11 system ``K m = U`` of eq. 8-9 with m34 = 1, solved by least
  squares.  ``normalise=True`` (default) first moves both point sets to their
  centroids and scales them to mean distance sqrt(2) (image) and sqrt(3)
  (world) -- Hartley's normalisation -- then solves the homogeneous form of
  eq. 7 by SVD and rescales to m34 = 1; this is far better conditioned (pixel
  values of hundreds times world values of tenths).  Both are exact on exact
  data.
* :func:`calibrate` -- DLT plus a per-point residual report and, with
  ``robust=True``, outlier rejection (least median of squares over random
  6-point samples, then iterative refits on the inliers, with a threshold set by
  the data's own noise).
* :func:`read_points` -- a CSV of correspondences with header columns
  ``u,v,X,Y,Z`` (px, mm; other columns such as ``label`` and ``position`` are
  kept for the report), with one-line errors naming the file and row.
* :func:`undistort_pixels` -- removes lens distortion with OpenCV (imported
  lazily) when the intrinsics and distortion are known.
* :func:`simulate_calibration` -- the paper's three-tilt procedure on
  rendered frames (this one function imports the renderer and the OpenCV
  detector, lazily).

World points are in metres inside; the CSV is in millimetres (converted with
:mod:`ballplate.units`).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ballplate import units
from ballplate.errors import CalibrationError

__all__ = [
    "CALIBRATION_TILT",
    "CalibrationError",
    "CalibrationResult",
    "PointSet",
    "SimulationResult",
    "calibrate",
    "dlt",
    "evaluation_grid",
    "read_points",
    "reprojection_residuals",
    "simulate_calibration",
    "undistort_pixels",
]

REQUIRED_COLUMNS = ("u", "v", "X", "Y", "Z")
MAX_MAGNITUDE = 1e6
"""px or mm: a CSV value beyond +-this is no pixel or plate point (a typo; and the fit would
overflow)."""
DUPLICATE_PIXEL_TOLERANCE = 1.0
"""px: two rows with the same world point whose pixels differ by more are an error."""



# ---- input -----------------------------------------------------------------
@dataclass(frozen=True)
class PointSet:
    """Correspondences read from a file.

    Attributes
    ----------
    uv : numpy.ndarray
        (n, 2) pixels.
    XYZ : numpy.ndarray
        (n, 3) world points, m.
    labels : list of str
        One label per row for reports (the ``label`` and ``position`` columns
        when present, else ``"row i"``).
    source : str
        File name (for messages).
    """

    uv: np.ndarray
    XYZ: np.ndarray
    labels: list[str]
    source: str = "<points>"


def read_points(path: str | Path) -> PointSet:
    """Read a correspondence CSV: header with ``u,v,X,Y,Z`` (px, mm), extra columns allowed.

    Raises
    ------
    CalibrationError
        Unreadable file, missing columns, wrong field count, non-numeric or
        non-finite values, values beyond +-:data:`MAX_MAGNITUDE` (px, mm); the
        message names the file and the data row (1 = first row after the header).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{p}: not a text (UTF-8) CSV file") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise CalibrationError(f"{p}: empty file; expected a header line with u,v,X,Y,Z")
    reader = csv.reader(lines)
    try:
        rows = list(reader)
    except csv.Error as exc:  # e.g. a field over csv's size limit (an unclosed quote)
        raise CalibrationError(f"{p}: row {reader.line_num - 1}: {exc}") from None
    header = [h.strip() for h in rows[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        hint = ""
        if len(header) == 1 and any(sep in header[0] for sep in ";\t"):
            hint = " (one field only: separate the columns with commas)"
        raise CalibrationError(
            f"{p}: header lacks column(s) {', '.join(missing)}; need u,v,X,Y,Z "
            f"(px and mm), got {','.join(header)}{hint}"
        )
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise CalibrationError(f"{p}: header repeats column(s) {', '.join(dupes)}")
    idx = {c: header.index(c) for c in REQUIRED_COLUMNS}
    uv, xyz, labels = [], [], []
    for row_no, fields_ in enumerate(rows[1:], start=1):
        if len(fields_) != len(header):
            raise CalibrationError(
                f"{p}: row {row_no}: {len(fields_)} fields, the header has {len(header)}"
            )
        vals = {}
        for c in REQUIRED_COLUMNS:
            s = fields_[idx[c]].strip()
            try:
                x = float(s)
            except ValueError:
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {s!r} is not a number"
                ) from None
            if not math.isfinite(x):
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {s!r} is not finite (NaN or inf)"
                )
            if abs(x) > MAX_MAGNITUDE:
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {s!r} is beyond +-{MAX_MAGNITUDE:g} "
                    f"({'px' if c in 'uv' else 'mm'}); check the row for a typo"
                )
            vals[c] = x
        uv.append((vals["u"], vals["v"]))
        xyz.append((vals["X"], vals["Y"], vals["Z"]))
        parts = [fields_[header.index(c)].strip() for c in ("label", "position") if c in header]
        labels.append(" @".join(parts) if parts else f"row {row_no}")
    if not uv:
        raise CalibrationError(f"{p}: no data rows after the header")
    return PointSet(
        uv=np.array(uv, dtype=float),
        XYZ=units.mm_to_m(np.array(xyz, dtype=float)),
        labels=labels,
        source=str(p),
    )


def _check(uv: np.ndarray, XYZ: np.ndarray, source: str) -> None:
    """The input checks of :func:`dlt`: count, finiteness, duplicates, coplanarity."""
    if uv.ndim != 2 or uv.shape[1] != 2 or XYZ.ndim != 2 or XYZ.shape[1] != 3:
        raise CalibrationError(
            f"{source}: need uv of shape (n, 2) and XYZ of shape (n, 3), got "
            f"{uv.shape} and {XYZ.shape}"
        )
    if len(uv) != len(XYZ):
        raise CalibrationError(f"{source}: {len(uv)} pixel rows but {len(XYZ)} world rows")
    bad = ~(np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(XYZ), axis=1))
    if np.any(bad):
        raise CalibrationError(f"{source}: row {int(np.argmax(bad)) + 1}: NaN or inf value")
    # the same world point twice: fine if it images to the same pixel (a repeated
    # observation, e.g. the plate centre in Table 1's three positions), an error if not
    _, first, inverse = np.unique(
        np.round(XYZ, 9), axis=0, return_index=True, return_inverse=True
    )
    inverse = inverse.ravel()
    for i in range(len(XYZ)):
        j = first[inverse[i]]
        if j != i and np.linalg.norm(uv[i] - uv[j]) > DUPLICATE_PIXEL_TOLERANCE:
            mm = np.round(units.m_to_mm(XYZ[i]), 3).tolist()
            raise CalibrationError(
                f"{source}: rows {j + 1} and {i + 1} give the same world point {mm} mm at "
                f"different pixels {uv[j].tolist()} and {uv[i].tolist()}; fix or remove one"
            )
    n_unique = len(first)
    if n_unique < 6:
        raise CalibrationError(
            f"{source}: {n_unique} distinct world points; DLT needs at least 6 (eq. 8-9: "
            f"11 unknowns, 2 equations per point)"
        )
    U = XYZ[first]
    s = np.linalg.svd(U - U.mean(axis=0), compute_uv=False)
    if s[2] <= 1e-6 * s[0]:
        raise CalibrationError(
            f"{source}: all {n_unique} world points lie in one plane, which does not fix M; "
            f"add a tilted plate position, as the paper does"
        )


def _normaliser(P: np.ndarray) -> np.ndarray:
    """Hartley similarity: centroid to 0, mean distance sqrt(dim)."""
    dim = P.shape[1]
    c = P.mean(axis=0)
    d = np.linalg.norm(P - c, axis=1).mean()
    s = math.sqrt(dim) / d if d > 0 else 1.0
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * c
    return T


def dlt(
    uv: np.ndarray, XYZ: np.ndarray, normalise: bool = True, *, source: str = "points"
) -> np.ndarray:
    """Projection matrix from correspondences by linear DLT (paper eq. 7-9).

    Parameters
    ----------
    uv : array_like
        (n, 2) pixels.
    XYZ : array_like
        (n, 3) world points (M acts on their units; m inside ballplate).
    normalise : bool
        Hartley normalisation and the homogeneous SVD solution (default), or the
        paper's inhomogeneous least squares with m34 = 1 on the raw data.
    source : str
        Name used in error messages.

    Returns
    -------
    numpy.ndarray
        (3, 4) M with m34 = 1.

    Raises
    ------
    CalibrationError
        Fewer than 6 distinct points, NaN/inf, a world point repeated at
        different pixels, all points coplanar.

    Examples
    --------
    Eight corners of a box seen by the paper's camera give its M back:

    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> cam = Camera.from_params(RigParams())
    >>> XYZ = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.1, 0.1)
    ...                 for z in (0.0, 0.02)])   # m
    >>> M = dlt(cam.project(XYZ), XYZ)
    >>> M.shape, np.allclose(M, cam.M)
    ((3, 4), True)
    >>> dlt(cam.project(XYZ[::2]), XYZ[::2])   # the 4 points at Z = 0 only
    Traceback (most recent call last):
    ...
    ballplate.errors.CalibrationError: points: 4 distinct world points; DLT needs at least 6 ...
    """
    uv = np.asarray(uv, dtype=float)
    XYZ = np.asarray(XYZ, dtype=float)
    _check(uv, XYZ, source)
    return _dlt(uv, XYZ, normalise, source)


def _dlt(uv: np.ndarray, XYZ: np.ndarray, normalise: bool, source: str = "points") -> np.ndarray:
    n = len(uv)
    if not normalise:
        # eq. 8: rows [X Y Z 1 0 0 0 0 -uX -uY -uZ] m = u m34, and the v row; m34 = 1
        K = np.zeros((2 * n, 11))
        K[0::2, 0:3] = XYZ
        K[0::2, 3] = 1.0
        K[1::2, 4:7] = XYZ
        K[1::2, 7] = 1.0
        K[0::2, 8:11] = -uv[:, 0:1] * XYZ
        K[1::2, 8:11] = -uv[:, 1:2] * XYZ
        U = uv.reshape(-1)
        m, *_ = np.linalg.lstsq(K, U, rcond=None)  # eq. 9, least squares
        return np.append(m, 1.0).reshape(3, 4)
    Ti = _normaliser(uv)
    Tw = _normaliser(XYZ)
    x = uv @ Ti[:2, :2].T + Ti[:2, 2]
    X = XYZ @ Tw[:3, :3].T + Tw[:3, 3]
    Xh = np.column_stack([X, np.ones(n)])
    A = np.zeros((2 * n, 12))
    # eq. 7 in homogeneous form: m1.X - u m3.X = 0, m2.X - v m3.X = 0
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -x[:, 0:1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -x[:, 1:2] * Xh
    _, _, Vt = np.linalg.svd(A)
    Mn = Vt[-1].reshape(3, 4)
    M = np.linalg.solve(Ti, Mn @ Tw)
    if abs(M[2, 3]) < 1e-12 * np.abs(M).max():
        raise CalibrationError(
            f"{source}: the fitted camera has m34 = 0 (the world origin lies in its focal "
            "plane); put the world origin where the camera sees it"
        )
    return M / M[2, 3]


def reprojection_residuals(M: np.ndarray, uv: np.ndarray, XYZ: np.ndarray) -> np.ndarray:
    """Distance (n,), px, between each pixel and the projection of its world point."""
    x = np.asarray(XYZ, float) @ M[:, :3].T + M[:, 3]
    return np.linalg.norm(x[:, :2] / x[:, 2:3] - np.asarray(uv, float), axis=1)


# ---- calibration with a report ---------------------------------------------
@dataclass
class CalibrationResult:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    M : numpy.ndarray
        (3, 4) projection matrix, m34 = 1, on the units of the world points (m).
    inliers : numpy.ndarray
        (n,) bool, rows used in the final fit (all True without ``robust``).
    residuals_px : numpy.ndarray
        (n,) reprojection error of every row with the final M, px.
    rms_px : float
        RMS of the residuals over the inliers, px.
    threshold_px : float
        Residual above which a row is rejected (robust) or flagged as suspect
        (plain fit), px.
    labels : list of str
        Row labels for the report.
    """

    M: np.ndarray
    inliers: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    threshold_px: float
    labels: list[str] = field(default_factory=list)

    @property
    def suspect(self) -> np.ndarray:
        """(n,) bool: rows whose residual exceeds the threshold."""
        return self.residuals_px > self.threshold_px

    def to_dict(self, mm: bool = True) -> dict:
        """Plain dict: ``M`` (in mm if ``mm``), ``inliers``, ``residuals_px``, ``rms_px``."""
        M = units.projection_m_to_mm(self.M) if mm else self.M
        return {
            "M": M.tolist(),
            "inliers": [bool(b) for b in self.inliers],
            "residuals_px": [float(r) for r in self.residuals_px],
            "rms_px": float(self.rms_px),
        }


def calibrate(
    uv: np.ndarray,
    XYZ: np.ndarray,
    robust: bool = False,
    *,
    threshold_px: float | None = None,
    min_threshold_px: float = 1.0,
    normalise: bool = True,
    labels: list[str] | None = None,
    source: str = "points",
    seed: int = 0,
    trials: int = 5000,
) -> CalibrationResult:
    """DLT calibration with a per-row residual report, optionally robust.

    Parameters
    ----------
    uv, XYZ : array_like
        (n, 2) pixels and (n, 3) world points (m).
    robust : bool
        Find outlier rows and refit on the inliers (:func:`_robust`: least
        median of squares over ``trials`` random 6-point samples, seeded with
        ``seed`` -- same data, same answer -- then refits on the inliers until
        the inlier set stops changing).
    threshold_px : float, optional
        Fixed inlier threshold, px.  Default: adaptive, 4 times the residual
        noise sigma estimated from the data (so hand-measured data such as
        Table 1, with pixels rounded and a few px of scatter, and sub-pixel
        detections are both judged on their own noise level).
    min_threshold_px : float
        Floor of the adaptive threshold, px.
    normalise : bool
        Passed to :func:`dlt`.
    labels : list of str, optional
        Row labels for the report.
    source : str
        Name for error messages.

    Raises
    ------
    CalibrationError
        See :func:`dlt`; also when robust mode finds fewer than 6 consistent
        non-coplanar points.

    Examples
    --------
    Twelve exact correspondences of the paper's camera, one of them 15 px off:

    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> cam = Camera.from_params(RigParams())
    >>> XYZ = np.array([[x, y, z] for x in (-0.1, 0.0, 0.1) for y in (-0.1, 0.1)
    ...                 for z in (0.0, 0.02)])   # m
    >>> uv = cam.project(XYZ)
    >>> uv[3, 0] += 15.0   # px
    >>> plain = calibrate(uv, XYZ)   # every row in the fit: the bad one is flagged
    >>> plain.suspect.nonzero()[0], bool(plain.rms_px > 1.0)
    (array([3]), True)
    >>> fit = calibrate(uv, XYZ, robust=True, trials=500)   # rejected, then refit
    >>> (~fit.inliers).nonzero()[0], bool(fit.rms_px < 1e-6), fit.labels[3]
    (array([3]), True, 'row 4')
    >>> round(float(fit.residuals_px[3]), 3)   # px
    15.0
    """
    uv = np.asarray(uv, dtype=float)
    XYZ = np.asarray(XYZ, dtype=float)
    _check(uv, XYZ, source)
    n = len(uv)
    labels = list(labels) if labels is not None else [f"row {i + 1}" for i in range(n)]
    if not robust:
        M = _dlt(uv, XYZ, normalise, source)
        res = reprojection_residuals(M, uv, XYZ)
        inl = np.ones(n, dtype=bool)
        # rows flagged (not rejected) above 4 sigma, sigma from the median residual
        thr = (
            float(threshold_px)
            if threshold_px is not None
            else max(4.0 * float(np.median(res)) / 1.1774, float(min_threshold_px))
        )
    else:
        M, inl, thr = _robust(
            uv, XYZ, threshold_px, min_threshold_px, normalise, seed, trials, source
        )
        res = reprojection_residuals(M, uv, XYZ)
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    return CalibrationResult(M, inl, res, rms, float(thr), labels)


def _nondegenerate(XYZ: np.ndarray) -> bool:
    U = np.unique(np.round(XYZ, 9), axis=0)
    if len(U) < 6:
        return False
    s = np.linalg.svd(U - U.mean(axis=0), compute_uv=False)
    return bool(s[2] > 1e-6 * s[0])


def _wmedian(x: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(x)
    c = np.cumsum(w[o])
    return float(x[o][np.searchsorted(c, 0.5 * c[-1])])


def _robust(uv, XYZ, thr, min_thr, normalise, seed, trials, source):
    """Outlier rejection: least-median-of-squares sampling, then iterative refits.

    1. ``trials`` random 6-point samples, each fitted by DLT; keep the one with
       the least (weighted) median residual (LMedS: no threshold needed, up to
       ~50 % outliers).
    2. Threshold: ``thr`` if given, else ``4 sigma`` (a 2-D Gaussian residual
       exceeds 4 sigma with probability 3e-4), sigma from the median residual
       (Rayleigh: median = 1.177 sigma), at least ``min_thr``.
    3. Refit on the inliers, re-estimate sigma from their residuals (with the
       fit's 11 degrees of freedom removed) and re-select, until stable.

    Repeated observations of one world point (Table 1 repeats three points in
    all three positions) weigh 1/k each, so they do not outvote the others.
    """
    n = len(uv)
    rng = np.random.default_rng(seed)
    _, group = np.unique(np.round(XYZ, 9), axis=0, return_inverse=True)
    group = group.ravel()
    weight = 1.0 / np.bincount(group)[group]
    best_med, best_r = np.inf, None
    for _ in range(int(trials)):
        idx = rng.choice(n, size=6, replace=False)
        if len(set(group[idx].tolist())) < 6:
            continue  # a repeated world point: the 6-point system is singular
        S = XYZ[idx]
        sv = np.linalg.svd(S - S.mean(axis=0), compute_uv=False)
        if sv[2] <= 1e-6 * sv[0]:
            continue  # coplanar sample
        try:
            M = _dlt(uv[idx], XYZ[idx], normalise)
        except (CalibrationError, np.linalg.LinAlgError):
            continue
        with np.errstate(all="ignore"):
            r = reprojection_residuals(M, uv, XYZ)
        r = np.where(np.isfinite(r), r, np.inf)
        med = _wmedian(r, weight)
        if med < best_med:
            best_med, best_r = med, r
    if best_r is None:
        raise CalibrationError(f"{source}: robust fit found no non-degenerate 6-point sample")

    def threshold(sigma: float) -> float:
        return float(thr) if thr is not None else max(4.0 * sigma, float(min_thr))

    inl = best_r < threshold(best_med / 1.1774)
    M = None
    for _ in range(30):
        if not _nondegenerate(XYZ[inl]):
            raise CalibrationError(
                f"{source}: robust fit found fewer than 6 consistent, non-coplanar points"
            )
        M = _dlt(uv[inl], XYZ[inl], normalise, source)
        r = reprojection_residuals(M, uv, XYZ)
        dof = max(2 * int(inl.sum()) - 11, 1)
        sigma = math.sqrt(float(np.sum(r[inl] ** 2)) / dof)
        new = r < threshold(sigma)
        if np.array_equal(new, inl):
            break
        inl = new
    return M, inl, threshold(sigma)


def undistort_pixels(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Ideal (pinhole) pixels from observed ones when K and distortion are known.

    Uses ``cv2.undistortPoints`` (imported here only) with ``P = K`` so the result
    stays in pixels, iterated to 1e-12 (OpenCV's default of 5 iterations leaves
    ~1e-3 px under strong distortion); calibrate on the result to get the pinhole M.
    OpenCV's model has no skew: ``K[0, 1]`` must be 0.
    """
    import cv2

    pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    out = cv2.undistortPoints(pts, K, np.asarray(dist, dtype=np.float64), None, None, K, crit)
    return out.reshape(np.shape(uv))


# ---- the paper's three-tilt procedure, simulated ----------------------------------
CALIBRATION_TILT = math.atan(0.19)
"""Paper sec. 2: positions 2 and 3 have alpha = beta = +-arctan 0.19 (10.76 deg)."""


@dataclass
class SimulationResult:
    """Result of :func:`simulate_calibration`.

    Attributes
    ----------
    result : CalibrationResult
        The calibration from the detected markers.
    M_true : numpy.ndarray
        The camera the frames were rendered with (m).
    tilts : numpy.ndarray
        (3, 2) plate positions used, rad.
    reproj_rms_px, reproj_max_px : float
        Estimated vs true projection of ball centres over the plate (grid of
        +-120 mm) at tilts up to +-10 deg, px.
    locate_rms_mm, locate_max_mm : float
        Localisation error on the same grid with :func:`locate_ball` using the
        estimated camera on exact silhouette centres from the true camera, mm.
    """

    result: CalibrationResult
    M_true: np.ndarray
    tilts: np.ndarray
    reproj_rms_px: float
    reproj_max_px: float
    locate_rms_mm: float
    locate_max_mm: float

    def to_dict(self) -> dict:
        """:meth:`CalibrationResult.to_dict` plus the error against the true camera."""
        d = self.result.to_dict()
        d["error_vs_true"] = {
            "M_true": units.projection_m_to_mm(self.M_true).tolist(),
            "reprojection_rms_px": self.reproj_rms_px,
            "reprojection_max_px": self.reproj_max_px,
            "localisation_rms_mm": self.locate_rms_mm,
            "localisation_max_mm": self.locate_max_mm,
        }
        return d


def evaluation_grid(n_pos: int = 7, n_tilt: int = 5, tilt_max: float = math.radians(10.0),
                    extent: float = 0.12):
    """Grid of ball positions (m) and tilts (rad) for accuracy figures.

    Returns ``(pos, tilt)``, each (n_pos^2 n_tilt^2, 2): positions on an
    ``n_pos x n_pos`` grid over +-``extent``, tilts on an ``n_tilt x n_tilt``
    grid over +-``tilt_max``.
    """
    g = np.linspace(-extent, extent, n_pos)
    t = np.linspace(-tilt_max, tilt_max, n_tilt)
    P = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    T = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    pos = np.repeat(P, len(T), axis=0)
    tilt = np.tile(T, (len(P), 1))
    return pos, tilt


def simulate_calibration(
    params,
    seed: int = 0,
    *,
    camera=None,
    nominal_M: np.ndarray | None = None,
    robust: bool = True,
) -> SimulationResult:
    """The paper's procedure end to end on rendered frames (sec. 2, Table 1, eq. 10-11).

    The simulated plate is tilted to the three positions (level, and
    alpha = beta = +-arctan 0.19), a marker frame is rendered at each, the 9
    markers are detected (searched near where a nominal camera puts them), their
    3-D coordinates are computed from the tilt (eq. 11, about the rotation
    centre h below the surface), and M is estimated from the 27 points.

    Parameters
    ----------
    params : RigParams
        The rig (its camera is the true camera unless ``camera`` is given).
    seed : int
        Renderer noise seed.
    camera : Camera, optional
        True camera to render with.
    nominal_M : array_like, optional
        (3, 4) camera (m) used only to know where to look for the markers
        (default: the true camera; a real rig would use a rough hand calibration).
    robust : bool
        Robust fit (default True).
    """
    from ballplate.vision.camera import Camera
    from ballplate.vision.detect import detect_markers
    from ballplate.vision.localize import ball_centre_world, locate_ball
    from ballplate.vision.render import MARKER_LABELS, Renderer

    cam = camera if camera is not None else Camera.from_params(params)
    nominal = Camera(nominal_M, cam.width, cam.height) if nominal_M is not None else cam
    ren = Renderer(cam, params, seed=seed)
    a = CALIBRATION_TILT
    tilts = np.array([[0.0, 0.0], [a, a], [-a, -a]])
    uv, XYZ, labels = [], [], []
    for k, tilt in enumerate(tilts):
        frame = ren.render_markers(tilt)
        exp = nominal.project(ren.marker_world(tilt))
        found = detect_markers(frame, exp)
        W = ren.marker_world(tilt)
        for i in range(len(found)):
            if np.all(np.isfinite(found[i])):
                uv.append(found[i])
                XYZ.append(W[i])
                labels.append(f"{MARKER_LABELS[i]} @{k + 1}")
    uv_a, XYZ_a = np.array(uv), np.array(XYZ)
    res = calibrate(uv_a, XYZ_a, robust=robust, labels=labels, source="simulated markers")
    est = Camera(res.M, cam.width, cam.height)
    pos, tilt = evaluation_grid()
    B = ball_centre_world(params, tilt, pos)
    d = np.linalg.norm(est.project(B) - cam.project(B), axis=1)
    e = cam.sphere_image_centre(B, float(params.ball.radius))
    loc = locate_ball(est, e, tilt, params)
    err = units.m_to_mm(np.linalg.norm(loc - pos, axis=1))
    return SimulationResult(
        result=res,
        M_true=cam.M.copy(),
        tilts=tilts,
        reproj_rms_px=float(np.sqrt(np.mean(d**2))),
        reproj_max_px=float(d.max()),
        locate_rms_mm=float(np.sqrt(np.mean(err**2))),
        locate_max_mm=float(err.max()),
    )
