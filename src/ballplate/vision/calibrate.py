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
from array import array
from collections.abc import Iterable, Iterator, Sequence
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
    "RowLabels",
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
DUPLICATE_PIXEL_TOLERANCE = 1.0
"""px: two rows with the same world point whose pixels differ by more are an error."""
DLT_CHUNK_ROWS = 65536
"""Correspondences per block of the DLT's QR reduction (a block's 2n x 12 rows: 12 MB)."""
LMEDS_SCORE_ROWS = 20000
"""Rows on which the robust fit's random samples are scored (all rows of smaller sets)."""
MAX_PIXEL = 1e6
"""px: a pixel coordinate beyond +-this in a CSV is refused (no sensor is that large)."""
MAX_WORLD_MM = 1e6
"""mm: a world coordinate beyond +-this (1 km) in a CSV is refused."""
RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
"""Median of the length of a 2-D standard normal vector (Rayleigh): 1.1774."""
TUKEY_C = 4.685
"""Tukey biweight tuning constant, in noise sigmas (95 % efficiency at Gaussian noise;
Holland & Welsch 1977)."""
REJECT_ALPHA = 0.01
"""Default family-wise significance: a row is rejected when a consistent row would
show a residual that large with probability below this, over all rows (Sidak)."""
SUSPECT_ALPHA = 0.05
"""Family-wise significance below which a kept row is reported as ``suspect``."""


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
    labels : sequence of str
        One label per row for reports (the ``label`` and ``position`` columns
        when present, else ``"row i"``, a :class:`RowLabels`).
    source : str
        File name (for messages).
    """

    uv: np.ndarray
    XYZ: np.ndarray
    labels: Sequence[str]
    source: str = "<points>"


class RowLabels(Sequence[str]):
    """The labels ``"row 1"``, ``"row 2"``, ... of a file without label columns, made on demand.

    A sequence of ``n`` strings that holds no string per row (a CSV of 10^6
    rows keeps only its numbers in memory).

    Examples
    --------
    >>> labels = RowLabels(3)
    >>> len(labels), labels[0], labels[-1], list(labels), labels.index("row 2")
    (3, 'row 1', 'row 3', ['row 1', 'row 2', 'row 3'], 1)
    >>> labels == ["row 1", "row 2", "row 3"]
    True
    """

    def __init__(self, n: int) -> None:
        self._n = int(n)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [f"row {k + 1}" for k in range(*i.indices(self._n))]
        k = int(i) + self._n if int(i) < 0 else int(i)
        if not 0 <= k < self._n:
            raise IndexError(f"row label {i} out of range (n = {self._n})")
        return f"row {k + 1}"

    def __eq__(self, other: object) -> bool:
        if isinstance(other, RowLabels):
            return other._n == self._n
        if isinstance(other, Sequence) and not isinstance(other, str):
            return list(self) == list(other)
        return NotImplemented

    def __hash__(self) -> int:
        return hash(("RowLabels", self._n))

    def __repr__(self) -> str:
        return f"RowLabels({self._n})"


def _data_lines(f: Iterable[str]) -> Iterator[str]:
    """The lines of a CSV that are neither blank nor ``#`` comments, one at a time."""
    for ln in f:
        if ln.strip() and not ln.lstrip().startswith("#"):
            yield ln


def read_points(path: str | Path) -> PointSet:
    """Read a correspondence CSV: header with ``u,v,X,Y,Z`` (px, mm), extra columns allowed.

    The file is read row by row into flat float arrays: memory is the numbers
    (40 bytes a row) plus, only when the file has ``label`` or ``position``
    columns, one label string a row.

    Raises
    ------
    CalibrationError
        Unreadable file, missing columns, wrong field count, non-numeric or
        non-finite values, pixels beyond +-``MAX_PIXEL`` px or world
        coordinates beyond +-``MAX_WORLD_MM`` mm; the message names the file
        and the data row (1 = first row after the header).
    """
    p = Path(path)
    try:
        with open(p, encoding="utf-8-sig", newline="") as f:
            return _read_points(p, f)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{p}: not a text (UTF-8) CSV file") from None
    except csv.Error as exc:  # e.g. a field over csv's size limit (an unclosed quote)
        raise CalibrationError(f"{p}: not a CSV file ({exc})") from None


def _read_points(p: Path, f: Iterable[str]) -> PointSet:
    reader = csv.reader(_data_lines(f))
    first = next(reader, None)
    if first is None:
        raise CalibrationError(f"{p}: empty file; expected a header line with u,v,X,Y,Z")
    header = [h.strip() for h in first]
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
    cols = [(c, header.index(c), MAX_PIXEL if c in "uv" else MAX_WORLD_MM,
             "px" if c in "uv" else "mm") for c in REQUIRED_COLUMNS]
    label_idx = [header.index(c) for c in ("label", "position") if c in header]
    values = array("d")  # u, v, X, Y, Z of every row, flat
    labels: list[str] = []
    n = 0
    for row_no, fields_ in enumerate(reader, start=1):
        if len(fields_) != len(header):
            raise CalibrationError(
                f"{p}: row {row_no}: {len(fields_)} fields, the header has {len(header)}"
            )
        for c, i, limit, unit in cols:
            s = fields_[i].strip()
            try:
                x = float(s)
            except ValueError:
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {_short(s)!r} is not a number"
                ) from None
            if not math.isfinite(x):
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {_short(s)!r} is not finite (NaN or inf)"
                )
            if abs(x) > limit:
                raise CalibrationError(
                    f"{p}: row {row_no}: column {c} = {_short(s)} {unit} is beyond "
                    f"+-{limit:,.0f} {unit}; columns u,v are pixels and X,Y,Z mm"
                )
            values.append(x)
        if label_idx:
            labels.append(" @".join(fields_[i].strip() for i in label_idx))
        n = row_no
    if n == 0:
        raise CalibrationError(f"{p}: no data rows after the header")
    a = np.frombuffer(values, dtype=float).reshape(n, 5)
    return PointSet(
        uv=a[:, 0:2].copy(),
        XYZ=units.mm_to_m(a[:, 2:5]),
        labels=labels if label_idx else RowLabels(n),
        source=str(p),
    )


def _short(s: str, width: int = 24) -> str:
    """``s`` as it is, or cut to ``width`` characters with an ellipsis."""
    return s if len(s) <= width else s[: width - 3] + "..."


def _unique_rows(XYZ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct world points (rounded to 1e-9), found with one stable sort.

    Returns ``(first, inverse)``: ``first[g]`` is the first row of distinct point
    ``g`` (points in lexicographic order, as ``numpy.unique(..., axis=0)``) and
    ``inverse[i]`` the point of row ``i``.
    """
    P = np.round(XYZ, 9)
    order = np.lexsort(P.T[::-1])  # stable: the first row of each point comes first
    S = P[order]
    new = np.ones(len(P), dtype=bool)
    new[1:] = np.any(S[1:] != S[:-1], axis=1)
    inverse = np.empty(len(P), dtype=np.intp)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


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
    first, inverse = _unique_rows(XYZ)
    # each row against the first row with its world point, all rows at once
    firsts = first[inverse.ravel()]
    apart = np.hypot(*(uv - uv[firsts]).T) > DUPLICATE_PIXEL_TOLERANCE
    if np.any(apart):
        i = int(np.argmax(apart))
        j = int(firsts[i])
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


def _dlt(uv: np.ndarray, XYZ: np.ndarray, normalise: bool, source: str = "points",
         w: np.ndarray | None = None) -> np.ndarray:
    """:func:`dlt` without the input checks; ``w`` (n,) weights the rows of each point
    (weighted least squares: both rows of point i are multiplied by sqrt(w_i))."""
    n = len(uv)
    sw = None if w is None else np.sqrt(np.asarray(w, float))
    if not normalise:
        # eq. 9, least squares of K m = U: [K | U] is reduced chunk by chunk to its 12 x 12
        # QR factor [[R, r], [0, rho]]; min |K m - U| is min |R m - r| (the same solution)
        R = np.zeros((0, 12))
        for k in range(0, n, DLT_CHUNK_ROWS):
            KU = _inhomogeneous_rows(uv[k : k + DLT_CHUNK_ROWS], XYZ[k : k + DLT_CHUNK_ROWS], R)
            _weigh(KU, len(R), sw, k)
            R = np.linalg.qr(KU, mode="r")
        m, *_ = np.linalg.lstsq(R[:11, :11], R[:11, 11], rcond=None)
        return np.append(m, 1.0).reshape(3, 4)
    Ti = _normaliser(uv)
    Tw = _normaliser(XYZ)
    # the 2n x 12 system of eq. 7 is reduced chunk by chunk to its 12 x 12 QR factor R
    # (A = Q R: A and R have the same right singular vectors), so memory stays linear in n
    R = np.zeros((0, 12))
    for k in range(0, n, DLT_CHUNK_ROWS):
        A = _homogeneous_rows(uv[k : k + DLT_CHUNK_ROWS], XYZ[k : k + DLT_CHUNK_ROWS], Ti, Tw, R)
        _weigh(A, len(R), sw, k)
        R = np.linalg.qr(A, mode="r")
    _, _, Vt = np.linalg.svd(R)
    Mn = Vt[-1].reshape(3, 4)
    M = np.linalg.solve(Ti, Mn @ Tw)
    if abs(M[2, 3]) < 1e-12 * np.abs(M).max():
        raise CalibrationError(
            f"{source}: the fitted camera has m34 = 0 (the world origin lies in its focal "
            "plane); put the world origin where the camera sees it"
        )
    return M / M[2, 3]


def _weigh(A: np.ndarray, head: int, sw: np.ndarray | None, k: int) -> None:
    """Multiply the two rows of each point of a chunk (below ``head`` rows of ``A``, the
    chunk's points starting at point ``k``) by ``sw`` of that point, in place."""
    if sw is not None:
        A[head:] *= np.repeat(sw[k : k + (len(A) - head) // 2], 2)[:, None]


def _inhomogeneous_rows(uv: np.ndarray, XYZ: np.ndarray,
                        head: np.ndarray | None = None) -> np.ndarray:
    """The 2n x 12 rows ``[K | U]`` of eq. 8 (m34 = 1) on raw points, below ``head``'s rows."""
    KU, out = _rows_below(head, len(uv))
    # rows [X Y Z 1 0 0 0 0 -uX -uY -uZ] m = u m34, and the v row
    KU[0::2, 0:3] = XYZ
    KU[0::2, 3] = 1.0
    KU[1::2, 4:7] = XYZ
    KU[1::2, 7] = 1.0
    KU[0::2, 8:11] = -uv[:, 0:1] * XYZ
    KU[1::2, 8:11] = -uv[:, 1:2] * XYZ
    KU[:, 11] = uv.reshape(-1)
    return out


def _homogeneous_rows(uv: np.ndarray, XYZ: np.ndarray, Ti: np.ndarray, Tw: np.ndarray,
                      head: np.ndarray | None = None) -> np.ndarray:
    """The 2n x 12 rows of eq. 7 in homogeneous form on Hartley-normalised points, below
    ``head``'s rows."""
    n = len(uv)
    A, out = _rows_below(head, n)
    x = uv @ Ti[:2, :2].T + Ti[:2, 2]
    X = XYZ @ Tw[:3, :3].T + Tw[:3, 3]
    Xh = np.column_stack([X, np.ones(n)])
    # m1.X - u m3.X = 0, m2.X - v m3.X = 0
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -x[:, 0:1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -x[:, 1:2] * Xh
    return out


def _rows_below(head: np.ndarray | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A zero (k + 2n) x 12 array in column-major order (LAPACK's QR is fastest on it) with
    ``head`` (k x 12) in its first rows; returns (the 2n rows below, the whole array)."""
    k = 0 if head is None else len(head)
    out = np.zeros((k + 2 * n, 12), order="F")
    if k:
        out[:k] = head
    return out[k:], out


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
    labels : sequence of str
        Row labels for the report (a list, or :class:`RowLabels`).
    sigma_px : float
        Noise sigma per image axis estimated from the data (robust: at the
        M-estimate, from the median residual of all rows; plain: from the
        median residual), px.
    significance : numpy.ndarray
        (n,) family-wise p-value of each row's residual under ``sigma_px``
        (:func:`significance`): near 1 is consistent, below ``alpha`` (0.01)
        is an outlier.
    """

    M: np.ndarray
    inliers: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    threshold_px: float
    labels: Sequence[str] = field(default_factory=list)
    sigma_px: float = float("nan")
    significance: np.ndarray | None = None

    @property
    def suspect(self) -> np.ndarray:
        """(n,) bool: rows whose residual exceeds the threshold, or whose significance is
        below ``SUSPECT_ALPHA`` (0.05: worth a look, not rejected)."""
        out = self.residuals_px > self.threshold_px
        if self.significance is not None:
            out = out | (self.significance < SUSPECT_ALPHA)
        return out

    def to_dict(self, mm: bool = True) -> dict:
        """Plain dict: ``M`` (in mm if ``mm``), ``inliers``, ``residuals_px``, ``rms_px``,
        ``sigma_px``, ``significance``."""
        M = units.projection_m_to_mm(self.M) if mm else self.M
        sig = self.significance
        return {
            "M": M.tolist(),
            "inliers": [bool(b) for b in self.inliers],
            "residuals_px": [float(r) for r in self.residuals_px],
            "rms_px": float(self.rms_px),
            "sigma_px": float(self.sigma_px),
            "significance": None if sig is None else [float(x) for x in sig],
        }


def calibrate(
    uv: np.ndarray,
    XYZ: np.ndarray,
    robust: bool = False,
    *,
    threshold_px: float | None = None,
    min_threshold_px: float = 1e-3,
    normalise: bool = True,
    labels: list[str] | None = None,
    source: str = "points",
    seed: int = 0,
    trials: int = 2000,
    alpha: float = REJECT_ALPHA,
) -> CalibrationResult:
    """DLT calibration with a per-row residual and significance report, optionally robust.

    Parameters
    ----------
    uv, XYZ : array_like
        (n, 2) pixels and (n, 3) world points (m).
    robust : bool
        Reject the rows inconsistent with the data's own noise and refit on
        the others (:func:`_robust`: a least-median-of-squares start from
        ``trials`` seeded 6-point samples, a Tukey M-estimate with the noise
        scale from the median residual, then a significance test per row).
        The rows kept do not depend on ``seed``.
    threshold_px : float, optional
        Fixed rejection threshold, px, instead of the significance test.
    min_threshold_px : float
        Floor of the adaptive threshold, px (exact data: round-off only).
    normalise : bool
        Passed to :func:`dlt`.
    labels : list of str, optional
        Row labels for the report.
    source : str
        Name for error messages.
    seed, trials : int
        The robust start's random samples.
    alpha : float
        Family-wise significance of the rejection test (robust) or of the
        ``suspect`` flag (plain fit).

    Raises
    ------
    CalibrationError
        See :func:`dlt`; also when robust mode finds fewer than 6 consistent
        non-coplanar points.

    Examples
    --------
    Twelve correspondences of the paper's camera with 0.2 px noise, one of them 15 px off:

    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> from ballplate.vision.camera import Camera
    >>> cam = Camera.from_params(RigParams())
    >>> XYZ = np.array([[x, y, z] for x in (-0.1, 0.0, 0.1) for y in (-0.1, 0.1)
    ...                 for z in (0.0, 0.02)])   # m
    >>> uv = cam.project(XYZ) + np.random.default_rng(0).normal(0.0, 0.2, (12, 2))   # px
    >>> uv[3, 0] += 15.0   # px
    >>> plain = calibrate(uv, XYZ)   # every row in the fit: the bad one is flagged
    >>> plain.suspect.nonzero()[0], bool(plain.rms_px > 1.0)
    (array([3]), True)
    >>> fit = calibrate(uv, XYZ, robust=True, trials=500)   # rejected, then refit
    >>> (~fit.inliers).nonzero()[0], bool(fit.rms_px < 0.3), fit.labels[3]
    (array([3]), True, 'row 4')
    >>> bool(fit.significance[3] < 1e-6), bool(fit.significance[0] > 0.5)
    (True, True)
    """
    uv = np.asarray(uv, dtype=float)
    XYZ = np.asarray(XYZ, dtype=float)
    _check(uv, XYZ, source)
    n = len(uv)
    # "row i" labels are made on demand (RowLabels): no string per row of a large set
    labels = RowLabels(n) if labels is None else (
        labels if isinstance(labels, RowLabels) else list(labels))
    if not robust:
        M = _dlt(uv, XYZ, normalise, source)
        res = reprojection_residuals(M, uv, XYZ)
        inl = np.ones(n, dtype=bool)
        group = _unique_rows(XYZ)[1]
        weight = 1.0 / np.bincount(group)[group]
        n_eff = float(weight.sum())
        sigma = robust_sigma(res, weight)
        # rows flagged (not rejected) when inconsistent with the median-based sigma
        thr = (float(threshold_px) if threshold_px is not None
               else max(threshold_for(sigma, n_eff, alpha), float(min_threshold_px)))
    else:
        M, inl, thr, sigma, n_eff = _robust(uv, XYZ, threshold_px, min_threshold_px,
                                            normalise, seed, trials, source, alpha)
        res = reprojection_residuals(M, uv, XYZ)
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    return CalibrationResult(M, inl, res, rms, float(thr), labels, float(sigma),
                             significance(res, sigma, n_eff))


def _nondegenerate(XYZ: np.ndarray) -> bool:
    U = XYZ[_unique_rows(XYZ)[0]]
    if len(U) < 6:
        return False
    s = np.linalg.svd(U - U.mean(axis=0), compute_uv=False)
    return bool(s[2] > 1e-6 * s[0])


def _wmedian(x: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(x)
    c = np.cumsum(w[o])
    return float(x[o][np.searchsorted(c, 0.5 * c[-1])])


def robust_sigma(r: np.ndarray, w: np.ndarray | None = None, n_params: int = 11) -> float:
    """Noise sigma per image axis, px, from 2-D residual lengths by their (weighted) median.

    The residual length of isotropic Gaussian noise is Rayleigh distributed,
    median ``1.1774 sigma``; a fit of ``n_params`` parameters to ``2 n`` numbers
    shrinks the residuals by ``sqrt((2n - n_params) / 2n)`` (``n`` the sum of the
    weights), which is undone.

    Examples
    --------
    >>> import numpy as np
    >>> e = np.random.default_rng(0).normal(0.0, 2.0, (20000, 2))   # px
    >>> round(robust_sigma(np.hypot(*e.T), n_params=0), 1)
    2.0
    """
    r = np.asarray(r, float)
    w = np.ones(len(r)) if w is None else np.asarray(w, float)
    n = float(np.sum(w))
    dof = max(2.0 * n - n_params, 1.0)
    return _wmedian(r, w) / RAYLEIGH_MEDIAN * math.sqrt(2.0 * n / dof)


def significance(r: np.ndarray, sigma: float, n: float) -> np.ndarray:
    """Per-row family-wise p-value: how likely one of ``n`` consistent rows is this far out.

    A consistent row's residual length over ``sigma`` is Rayleigh (chi with 2
    degrees of freedom): ``P(r > x) = exp(-x^2 / (2 sigma^2))``; over ``n``
    rows (Sidak) ``1 - (1 - P)^n``.  Small values mean inconsistent.

    Examples
    --------
    >>> significance(np.array([0.0, 4.0, 8.0]), sigma=1.0, n=27).round(4)
    array([1.   , 0.009, 0.   ])
    """
    r = np.asarray(r, float)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        p = np.exp(-0.5 * (r / sigma) ** 2) if sigma > 0 else np.where(r > 0, 0.0, 1.0)
        return -np.expm1(float(n) * np.log1p(-np.minimum(p, 1.0 - 1e-16))) if n > 1 else p


def threshold_for(sigma: float, n: float, alpha: float = REJECT_ALPHA) -> float:
    """Residual, px, at which :func:`significance` falls to ``alpha``:
    ``sigma sqrt(-2 ln(1 - (1 - alpha)^(1/n)))``."""
    p = -math.expm1(math.log1p(-alpha) / max(float(n), 1.0))
    return float(sigma) * math.sqrt(-2.0 * math.log(p))


def _lmeds(uv, XYZ, normalise, seed, trials, weight, group, source):
    """Least-median-of-squares start: ``trials`` seeded 6-point samples, each fitted by
    DLT, scored by the weighted median residual over at most ``LMEDS_SCORE_ROWS`` rows."""
    n = len(uv)
    rng = np.random.default_rng(seed)
    if n > LMEDS_SCORE_ROWS:
        score = np.sort(np.random.default_rng([seed, 1]).choice(n, LMEDS_SCORE_ROWS,
                                                                replace=False))
    else:
        score = np.arange(n)
    uv_s, XYZ_s, w_s = uv[score], XYZ[score], weight[score]
    best_med, best_M = np.inf, None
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
            r = reprojection_residuals(M, uv_s, XYZ_s)
        med = _wmedian(np.where(np.isfinite(r), r, np.inf), w_s)
        if med < best_med:
            best_med, best_M = med, M
    if best_M is None:
        raise CalibrationError(f"{source}: robust fit found no non-degenerate 6-point sample")
    return best_M, score


HUBER_K = 1.345
"""Huber tuning constant, in noise sigmas (95 % efficiency at Gaussian noise)."""


def _irls(M, uv, XYZ, w, n_params, normalise, source, kind: str, iterations: int = 100):
    """Iteratively reweighted DLT from ``M``: Huber (``kind="huber"``, convex: one
    minimum) or Tukey's biweight (``"tukey"``); the scale is re-estimated at every
    step from the weighted median residual (:func:`robust_sigma`)."""
    old = None
    for _ in range(iterations):
        with np.errstate(all="ignore"):
            r = reprojection_residuals(M, uv, XYZ)
        r = np.where(np.isfinite(r), r, np.inf)
        sigma = robust_sigma(r, w, n_params)
        if not sigma > 0:
            break  # exact data: M fits every consistent row
        if kind == "huber":
            k = HUBER_K * sigma
            rw = np.where(r <= k, 1.0, k / np.maximum(r, k))
        else:
            rw = np.clip(1.0 - (r / (TUKEY_C * sigma)) ** 2, 0.0, None) ** 2
        if old is not None and np.max(np.abs(rw - old)) < 1e-9:
            break
        old = rw
        keep = rw > 0
        if not _nondegenerate(XYZ[keep]):
            break
        try:
            M = _dlt(uv[keep], XYZ[keep], normalise, source, w=(rw * w)[keep])
        except (CalibrationError, np.linalg.LinAlgError):
            break
    return M


def _robust(uv, XYZ, thr, min_thr, normalise, seed, trials, source, alpha=REJECT_ALPHA):
    """Outlier rejection on the data's own noise scale; for data with one clear answer
    the rows it keeps do not depend on ``seed``.

    1. Two starts: the plain DLT refined by a Huber M-estimate (convex in the
       DLT's linear system: one answer, no randomness), and least median of
       squares (:func:`_lmeds`, seeded random samples, high breakdown: up to
       ~50 % gross errors).
    2. From each, an M-estimate with Tukey's biweight
       (``w = (1 - (r / c sigma)^2)^2``, ``c = 4.685``, zero beyond), the noise
       scale ``sigma`` re-estimated at every step from the weighted median
       residual of all rows (:func:`robust_sigma`), until the weights settle.
    3. Rows are rejected when inconsistent with that ``sigma`` at family-wise
       level ``alpha`` (:func:`significance`, threshold :func:`threshold_for`,
       at least ``min_thr``), or above ``thr`` px when that is given.
    4. Of the two, the fit with the higher likelihood under a mixture of
       Gaussian noise (the kept rows, at ``sigma``) and gross errors spread
       uniformly over the pixels' bounding box (the rejected rows) is kept
       (as MLESAC, Torr & Zisserman 2000); then the DLT of its kept rows,
       each weighted by its biweight (the M-estimate on every row).

    Repeated observations of one world point (Table 1 repeats three points in
    all three positions) weigh 1/k each, so they do not outvote the others.

    Returns ``(M, inliers, threshold_px, sigma_px, n_eff)``.
    """
    group = _unique_rows(XYZ)[1]
    weight = 1.0 / np.bincount(group)[group]
    n_eff = float(np.sum(weight))
    M_lmeds, score = _lmeds(uv, XYZ, normalise, seed, trials, weight, group, source)
    uv_s, XYZ_s, w_s = uv[score], XYZ[score], weight[score]
    n_params = 11 * len(score) / len(uv)  # the fit's parameters, per scored share of rows
    ext = np.ptp(uv, axis=0)
    log_area = math.log(max(float(ext[0]) * float(ext[1]), 1.0))  # gross-error density, px^-2
    starts = []
    try:
        M_ls = _dlt(uv_s, XYZ_s, normalise, source, w=w_s)
        starts.append(_irls(M_ls, uv_s, XYZ_s, w_s, n_params, normalise, source, "huber"))
    except (CalibrationError, np.linalg.LinAlgError):
        pass
    starts.append(M_lmeds)
    best = None
    for M0 in starts:
        M = _irls(M0, uv_s, XYZ_s, w_s, n_params, normalise, source, "tukey")
        with np.errstate(all="ignore"):
            r = reprojection_residuals(M, uv, XYZ)
        r = np.where(np.isfinite(r), r, np.inf)
        sigma = robust_sigma(r, weight)
        limit = float(thr) if thr is not None else max(threshold_for(sigma, n_eff, alpha),
                                                       float(min_thr))
        inl = r <= limit
        s2 = max(sigma, float(min_thr)) ** 2
        nll = float(np.sum(weight[inl] * (math.log(2 * math.pi * s2) + 0.5 * r[inl] ** 2 / s2))
                    + np.sum(weight[~inl]) * log_area)
        if best is None or nll < best[0] - 1e-9:
            best = (nll, inl, limit, sigma, r)
    _, inl, limit, sigma, r = best
    if not _nondegenerate(XYZ[inl]):
        raise CalibrationError(
            f"{source}: robust fit found fewer than 6 consistent, non-coplanar points"
        )
    # the final fit: the kept rows with their biweights (all rows of a large set)
    tw = np.clip(1.0 - (r / (TUKEY_C * max(sigma, float(min_thr)))) ** 2, 0.0, None) ** 2
    keep = inl & (tw > 0)
    if not _nondegenerate(XYZ[keep]):
        keep, tw = inl, np.ones(len(r))
    M = _dlt(uv[keep], XYZ[keep], normalise, source, w=(tw * weight)[keep])
    return M, inl, limit, sigma, n_eff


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
    points : PointSet, optional
        The detected markers the calibration was fitted to: pixels, world
        points (m) and labels, one row per row of ``result``.
    """

    result: CalibrationResult
    M_true: np.ndarray
    tilts: np.ndarray
    reproj_rms_px: float
    reproj_max_px: float
    locate_rms_mm: float
    locate_max_mm: float
    points: PointSet | None = None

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
        points=PointSet(uv_a, XYZ_a, labels, source="simulated markers"),
    )
