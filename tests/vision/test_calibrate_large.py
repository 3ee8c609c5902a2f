"""Calibration at scale and on absurd input (issue 11, items 2 and 10).

A DLT fit on 10^6 rows used a full-matrices SVD of the 2n x 12 system (a 2n x 2n U:
29 TiB) and the CSV reader kept several Python objects per row; now the fit
reduces the system chunk by chunk to its 12 x 12 QR factor and the reader keeps
only the numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_camera import random_camera  # tests/ is on sys.path (pytest)

import ballplate.vision.calibrate as cal
from ballplate import units
from ballplate.cli import main
from ballplate.vision.calibrate import CalibrationError, RowLabels, calibrate, dlt, read_points

SRC = Path(cal.__file__).resolve().parents[2]

N_ROWS = 1_000_000
READ_BOUND_MB = 160.0
"""The reader's peak over the interpreter: the numbers are 40 bytes a row (u, v, X, Y, Z);
the flat array and the two arrays it is split into hold them twice (80 MB for 10^6 rows);
twice that as margin.  The old reader (lines, tuples and labels: ~600 bytes a row) took
600 MB."""
FIT_BOUND_MB = 500.0
"""The whole run's peak over the interpreter: the rows (80 MB), a few n-vectors of the fit
(residuals, masks, sort indexes: 8-24 MB each) and one 2 x 65536 x 12 block of the system
(12.6 MB).  The 2n x 12 system itself would be 192 MB, its full SVD's U 32 TB."""

_CHILD = """
import json, resource, sys
import numpy as np
from ballplate.vision.calibrate import calibrate, read_points

def peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB

base = peak_mb()
pts = read_points(sys.argv[1])
read = peak_mb() - base
plain = calibrate(pts.uv, pts.XYZ)
robust = calibrate(pts.uv, pts.XYZ, robust=True, trials=300, seed=0)
print(json.dumps({"read_mb": read, "peak_mb": peak_mb() - base,
                  "labels": type(pts.labels).__name__,
                  "M_plain": plain.M.tolist(), "M_robust": robust.M.tolist(),
                  "rejected": np.flatnonzero(~robust.inliers).tolist()}))
"""


def _grid_error_px(M: np.ndarray, cam) -> float:
    """Largest distance, px, between M's and the camera's projections over the plate."""
    g = np.linspace(-0.12, 0.12, 9)
    P = np.array([[x, y, z] for x in g for y in g for z in (-0.03, 0.0, 0.03)])
    x = P @ M[:, :3].T + M[:, 3]
    return float(np.max(np.linalg.norm(x[:, :2] / x[:, 2:3] - cam.project(P), axis=1)))


def test_a_million_rows_calibrate_in_memory_linear_in_the_rows(tmp_path):
    rng = np.random.default_rng(11)
    cam = random_camera(rng)[0]
    XYZ = np.column_stack([rng.uniform(-0.12, 0.12, N_ROWS), rng.uniform(-0.12, 0.12, N_ROWS),
                           rng.uniform(-0.03, 0.03, N_ROWS)])  # m
    uv = cam.project(XYZ) + rng.normal(0.0, 0.3, (N_ROWS, 2))  # px
    bad = rng.choice(N_ROWS, 5000, replace=False)
    uv[bad, 0] += 40.0  # 0.5 % gross outliers, px
    path = tmp_path / "points.csv"
    with path.open("w") as fh:
        fh.write("u,v,X,Y,Z\n")
        np.savetxt(fh, np.column_stack([uv, units.m_to_mm(XYZ)]), delimiter=",", fmt="%.5f")
    del XYZ, uv
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True,
                         text=True, env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert r["read_mb"] < READ_BOUND_MB, r["read_mb"]
    assert r["peak_mb"] < FIT_BOUND_MB, r["peak_mb"]
    assert r["labels"] == "RowLabels"  # no string per row
    # 10^6 rows of 0.3 px noise: the robust fit is the camera to a few thousandths of a pixel
    assert _grid_error_px(np.array(r["M_robust"]), cam) < 0.02
    assert set(bad.tolist()) <= set(r["rejected"])
    assert len(r["rejected"]) < len(bad) + 0.001 * N_ROWS  # and few good rows with them
    assert _grid_error_px(np.array(r["M_plain"]), cam) < 1.0  # biased by the outliers only


@pytest.mark.parametrize("normalise", [True, False])
def test_chunked_dlt_is_the_direct_least_squares_solution(monkeypatch, normalise):
    """The QR reduction, in one block or in many, gives the solution of the whole system
    (the homogeneous SVD, or lstsq with m34 = 1) to round-off."""
    rng = np.random.default_rng(3)
    cam = random_camera(rng)[0]
    n = 500
    XYZ = rng.uniform(-0.12, 0.12, (n, 3)) * [1.0, 1.0, 0.25]
    uv = cam.project(XYZ) + rng.normal(0.0, 0.5, (n, 2))
    if normalise:
        Ti, Tw = cal._normaliser(uv), cal._normaliser(XYZ)
        _, _, Vt = np.linalg.svd(cal._homogeneous_rows(uv, XYZ, Ti, Tw))
        M = np.linalg.solve(Ti, Vt[-1].reshape(3, 4) @ Tw)
        ref = M / M[2, 3]
    else:
        KU = cal._inhomogeneous_rows(uv, XYZ)
        m, *_ = np.linalg.lstsq(KU[:, :11], KU[:, 11], rcond=None)
        ref = np.append(m, 1.0).reshape(3, 4)
    one = dlt(uv, XYZ, normalise)
    monkeypatch.setattr(cal, "DLT_CHUNK_ROWS", 37)  # 14 blocks, the last one short
    many = dlt(uv, XYZ, normalise)
    scale = np.abs(ref).max()
    assert np.max(np.abs(one - ref)) < 1e-9 * scale
    assert np.max(np.abs(many - ref)) < 1e-9 * scale


def test_unique_rows_are_numpy_unique():
    rng = np.random.default_rng(5)
    XYZ = rng.integers(-2, 3, (400, 3)) * 0.01 + rng.choice([0.0, 1e-12], (400, 3))
    _, first, inverse = np.unique(np.round(XYZ, 9), axis=0, return_index=True,
                                  return_inverse=True)
    f, inv = cal._unique_rows(XYZ)
    np.testing.assert_array_equal(f, first)
    np.testing.assert_array_equal(inv, inverse.ravel())


def test_duplicate_rows_found_without_a_loop_name_the_first_pair(tmp_path):
    rng = np.random.default_rng(2)
    cam = random_camera(rng)[0]
    XYZ = rng.uniform(-0.1, 0.1, (50, 3))
    XYZ[[30, 40]] = XYZ[7]
    uv = cam.project(XYZ)
    uv[40] += 5.0  # row 41 sees row 8's point 5 px away; row 31 sees it where row 8 does
    with pytest.raises(CalibrationError, match=r"rows 8 and 41 give the same world point"):
        calibrate(uv, XYZ)


def test_csv_pixels_beyond_a_million_are_refused_with_the_row(tmp_path):
    p = tmp_path / "pts.csv"
    p.write_text("u,v,X,Y,Z\n1,2,0,0,0\n3,-1e308,0,0,0\n")
    with pytest.raises(CalibrationError) as info:
        read_points(p)
    msg = str(info.value)
    assert str(p) in msg and "row 2: column v = -1e308 px is beyond +-1,000,000 px" in msg
    p.write_text("u,v,X,Y,Z\n1,2,0,0,1e300\n")
    with pytest.raises(CalibrationError, match=r"row 1: column Z = 1e300 mm is beyond"):
        read_points(p)
    long = "9" * 400
    p.write_text(f"u,v,X,Y,Z\n{long},2,0,0,0\n")
    r = CliRunner().invoke(main, ["calibrate", str(p)])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
    assert len(r.output) < 300  # the 400 digits are cut


def _table_lines(output: str) -> list[str]:
    lines = output.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("row "))
    end = lines.index("", head)
    return lines[head : end]


def test_calibration_table_keeps_its_columns_for_any_value(tmp_path):
    """Large but allowed values (900 m, a 10^5 px residual) print in exponent form: every
    row of the table is as wide as the header."""
    rng = np.random.default_rng(9)
    cam = random_camera(rng)[0]
    XYZ = rng.uniform(-0.1, 0.1, (12, 3))
    uv = cam.project(XYZ)
    rows = np.column_stack([uv, units.m_to_mm(XYZ)])
    rows[3] = [999999.0, -999999.0, 900000.0, -900000.0, 0.5]  # px, mm: inside the limits
    p = tmp_path / "pts.csv"
    p.write_text("u,v,X,Y,Z\n" + "\n".join(",".join(f"{v:.6f}" for v in r) for r in rows))
    r = CliRunner().invoke(main, ["calibrate", str(p)])
    assert r.exit_code == 0, r.output
    table = _table_lines(r.output)
    width = len(table[0]) - len("status")  # status words differ in length
    for ln in table[1:]:
        assert len(ln.rsplit(" ", 1)[0].rstrip()) <= width, ln
    assert "e+05" in table[4]
    # (the file's own path, as long as the test's folder, is not the table's width)
    assert all(len(ln.replace(str(p), p.name)) < 120 for ln in r.output.splitlines())


def test_calibrate_simulate_prints_the_detected_markers():
    r = CliRunner().invoke(main, ["calibrate", "--simulate"])
    assert r.exit_code == 0, r.output
    table = _table_lines(r.output)[1:]
    assert len(table) == 27
    for ln in table:
        cells = ln.split()
        # row, label (e.g. "x+ @2": two words), u, v, X, Y, Z, residual, status
        u, v, X, Y, Z = (float(c) for c in cells[3:8])
        assert 0 < u < 640 and 0 < v < 480 and abs(X) <= 120.01 and abs(Y) <= 120.01
    first = table[0].split()
    assert first[1:3] == ["O", "@1"] and [float(c) for c in first[5:8]] == [0.0, 0.0, 0.0]


def test_row_labels_are_made_on_demand():
    labels = RowLabels(10**9)  # no list of a billion strings
    assert len(labels) == 10**9 and labels[10**9 - 1] == "row 1000000000"
    assert labels[2:4] == ["row 3", "row 4"]
    with pytest.raises(IndexError):
        labels[10**9]
