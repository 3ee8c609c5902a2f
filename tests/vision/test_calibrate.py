"""DLT calibration (paper eq. 7-10), robust mode, Table 1, bad files, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_camera import random_camera as random_krt_camera  # tests/ is on sys.path (pytest)

from ballplate import units
from ballplate.cli import main
from ballplate.model.params import PAPER_M_MM, RigParams
from ballplate.vision.calibrate import (
    CALIBRATION_TILT,
    CalibrationError,
    calibrate,
    dlt,
    evaluation_grid,
    read_points,
    reprojection_residuals,
    simulate_calibration,
    undistort_pixels,
)
from ballplate.vision.camera import Camera
from ballplate.vision.localize import rotation

ROOT = Path(__file__).resolve().parents[2]
TABLE1 = ROOT / "data" / "table1.csv"
BAD = Path(__file__).resolve().parents[1] / "data" / "bad_calibration"


def random_camera(rng) -> Camera:
    """A camera 0.5-1.5 m above the plate looking roughly down (random K, R, t)."""
    return random_krt_camera(rng)[0]


def random_points(rng, n: int) -> np.ndarray:
    """World points over a plate tilted by up to ~11 degrees, m."""
    return np.column_stack([rng.uniform(-0.15, 0.15, (n, 2)), rng.uniform(-0.03, 0.03, n)])


@pytest.mark.parametrize("normalise", [True, False])
def test_exact_correspondences_recover_M(normalise):
    rng = np.random.default_rng(1)
    for _ in range(20):
        cam = random_camera(rng)
        X = random_points(rng, int(rng.integers(6, 40)))
        M = dlt(cam.project(X), X, normalise=normalise)
        assert M[2, 3] == 1.0
        rel = np.abs(M - cam.M).max() / np.abs(cam.M).max()
        assert rel < 1e-9


def test_paper_method_is_eq8_least_squares():
    """normalise=False solves eq. 8-9 K m = U: check against a hand-built K, U."""
    rng = np.random.default_rng(2)
    cam = random_camera(rng)
    X = random_points(rng, 12)
    uv = cam.project(X) + rng.normal(0, 0.5, (12, 2))
    rows = []
    rhs = []
    for (u, v), (x, y, z) in zip(uv, X, strict=True):
        rows.append([x, y, z, 1, 0, 0, 0, 0, -u * x, -u * y, -u * z])
        rows.append([0, 0, 0, 0, x, y, z, 1, -v * x, -v * y, -v * z])
        rhs += [u, v]  # u m34, v m34 with m34 = 1
    m = np.linalg.solve(np.array(rows).T @ np.array(rows), np.array(rows).T @ np.array(rhs))
    np.testing.assert_allclose(dlt(uv, X, normalise=False), np.append(m, 1).reshape(3, 4),
                               rtol=1e-7)


def test_residuals_match_the_pixel_noise():
    rng = np.random.default_rng(3)
    sigma = 0.5
    for _ in range(5):
        cam = random_camera(rng)
        X = random_points(rng, 200)
        uv = cam.project(X) + rng.normal(0, sigma, (200, 2))
        res = calibrate(uv, X)
        # E[sum r^2] = (2n - 11) sigma^2 for a linear fit of 11 parameters
        expected = sigma * math.sqrt((2 * 200 - 11) / 200)
        assert res.rms_px == pytest.approx(expected, rel=0.12)
        assert res.inliers.all()


def test_robust_mode_finds_the_outliers():
    rng = np.random.default_rng(4)
    for _ in range(3):
        cam = random_camera(rng)
        X = random_points(rng, 60)
        uv = cam.project(X) + rng.normal(0, 0.3, (60, 2))
        bad = rng.choice(60, size=8, replace=False)
        ang = rng.uniform(0, 2 * np.pi, 8)
        uv[bad] += rng.uniform(5, 60, (8, 1)) * np.column_stack([np.cos(ang), np.sin(ang)])
        res = calibrate(uv, X, robust=True)
        np.testing.assert_array_equal(np.flatnonzero(~res.inliers), np.sort(bad))
        assert res.rms_px < 0.5
        # the refit projects like the true camera over the plate volume (M's Z column
        # is weakly fixed by +-3 cm of depth, so compare images, not entries)
        Xg = random_points(rng, 300)
        d = np.linalg.norm(Camera(res.M).project(Xg) - cam.project(Xg), axis=1)
        assert np.sqrt(np.mean(d**2)) < 0.3  # px; ~sigma sqrt(11 / 52) expected
        # the plain fit is spoiled by them
        assert calibrate(uv, X).rms_px > 2.0


def test_robust_mode_is_deterministic():
    a = read_points(TABLE1)
    r1 = calibrate(a.uv, a.XYZ, robust=True)
    r2 = calibrate(a.uv, a.XYZ, robust=True)
    np.testing.assert_array_equal(r1.M, r2.M)
    np.testing.assert_array_equal(r1.inliers, r2.inliers)


def test_robust_rows_do_not_depend_on_the_seed_and_sigma_is_the_noise():
    """Synthetic rows with 0.5 px noise and gross errors: the same rows go for every seed
    of the random start, exactly the gross ones, and the noise scale is found."""
    rng = np.random.default_rng(11)
    cam = random_camera(rng)
    X = random_points(rng, 80)
    noise = rng.normal(0, 0.5, (80, 2))
    uv = cam.project(X) + noise
    bad = rng.choice(80, size=6, replace=False)
    uv[bad] += rng.choice([-1, 1], (6, 2)) * rng.uniform(8, 40, (6, 2))
    fits = [calibrate(uv, X, robust=True, seed=s, trials=300) for s in range(6)]
    for f in fits:
        np.testing.assert_array_equal(f.inliers, fits[0].inliers)
    rejected = set(np.flatnonzero(~fits[0].inliers).tolist())
    assert set(bad.tolist()) <= rejected
    # besides the gross errors, only a row whose own noise is a 3.8 sigma draw (the 5 %
    # tail of the largest of 80 Rayleigh draws) goes: the test is at its stated level
    extra = sorted(rejected - set(bad.tolist()))
    assert len(extra) <= 1 and all(np.hypot(*noise[i]) > 3.5 * 0.5 for i in extra)
    assert fits[0].sigma_px == pytest.approx(0.5, rel=0.2)
    # rejected exactly when not significant at 1 %: the test and the threshold agree
    f = fits[0]
    np.testing.assert_array_equal(~f.inliers, f.residuals_px > f.threshold_px)
    assert np.all(f.significance[~f.inliers] < 0.01)


def test_a_fixed_threshold_overrides_the_test():
    pts = read_points(TABLE1)
    res = calibrate(pts.uv, pts.XYZ, robust=True, threshold_px=8.0, labels=pts.labels)
    assert res.threshold_px == 8.0
    assert np.all(res.residuals_px[~res.inliers] > 8.0)
    assert (~res.inliers).sum() > 2  # tighter than the data's own 4 px noise: more go


# ---- Table 1 ------------------------------------------------------------------------
def test_table1_is_shipped_as_printed():
    pts = read_points(TABLE1)
    assert len(pts.uv) == 27
    lab = dict(zip(pts.labels, zip(pts.uv.tolist(), units.m_to_mm(pts.XYZ).tolist(),
                                   strict=True), strict=True))
    # spot checks against the printed table (Wu et al. 2019, Table 1)
    assert lab["x+ @1"][0] == [224, 124]  # the printed typo (eq. 10 gives ~(223, 412))
    assert lab["x-y- @2"][0] == [525, 239]
    assert lab["x+y+ @3"][0] == [226, 273]
    np.testing.assert_allclose(lab["x+ @2"][1], [117.802, 0, 22.864])
    np.testing.assert_allclose(lab["x-y- @3"][1], [-57.768, -57.768, 22.864])
    np.testing.assert_allclose(lab["x+y- @2"][1], [60, -60, 0])


def test_paper_eq10_misses_three_printed_rows():
    """Eq. 10 (the paper's own M) projects the printed world points to within ~8 px
    of the printed pixels except three rows: Table 1 has transcription errors."""
    pts = read_points(TABLE1)
    r = reprojection_residuals(units.projection_mm_to_m(np.array(PAPER_M_MM)), pts.uv, pts.XYZ)
    far = {lab for lab, x in zip(pts.labels, r, strict=True) if x > 10}
    assert far == {"x+ @1", "x-y- @2", "x+y+ @3"}
    assert r[pts.labels.index("x+ @1")] > 250
    assert np.median(r) < 6  # px: the others scatter by a few pixels


MISPRINTED = {"x+ @1", "x-y- @2", "x+y+ @3"}
"""The rows of Table 1 that the paper's own eq. 10 misses by more than 8 px."""


@pytest.mark.parametrize("seed", range(8))
def test_table1_robust_fit_names_only_the_misprinted_rows(seed):
    pts = read_points(TABLE1)
    res = calibrate(pts.uv, pts.XYZ, robust=True, labels=pts.labels, seed=seed)
    rejected = {lab for lab, ok in zip(pts.labels, res.inliers, strict=True) if not ok}
    named = {lab for lab, s in zip(pts.labels, res.suspect, strict=True) if s}
    # the two gross errors are rejected; x+y+ @3 (14 px, 3.5 sigma) is named suspect and
    # kept: at 1 % over 21 points it is not inconsistent with the data's 3.9 px noise
    assert rejected == {"x+ @1", "x-y- @2"}
    assert named == MISPRINTED
    assert res.sigma_px == pytest.approx(3.9, abs=0.3)
    # eq. 10 fits the kept rows on about the same scale: the noise is the table's own
    M10 = units.projection_mm_to_m(np.array(PAPER_M_MM))
    r10 = reprojection_residuals(M10, pts.uv, pts.XYZ)
    assert np.median(r10[res.inliers]) / 1.1774 == pytest.approx(res.sigma_px, rel=0.25)
    # M lands close to eq. 10 over the plate (was ~10 px away with the old fit)
    g = np.linspace(-0.12, 0.12, 9)
    P = np.array([[x, y, 0.0] for x in g for y in g])
    d = np.linalg.norm(Camera(res.M).project(P) - Camera(M10).project(P), axis=1)
    assert d.mean() < 3.0 and d.max() < 8.0  # px
    # the plain fit of all 27 rows is ruined by them (and flags x+ @1)
    plain = calibrate(pts.uv, pts.XYZ, labels=pts.labels)
    assert plain.rms_px > 30
    assert plain.suspect[pts.labels.index("x+ @1")]


def test_table1_tilted_coordinates_are_not_one_rotation():
    """Positions 2 and 3 as printed are not position 1 under one rigid motion: the
    best (Kabsch) fit, a ~15.4 deg turn about the diagonal x = -y (the markers x+y-,
    x-y+ and O do not move in the table), misses the four axis markers by 2.18 mm,
    against a printing precision of 0.001 mm; and eq. 11 with alpha = beta =
    +-arctan 0.19, the paper's stated tilts, misses by over 40 mm (the closest sign
    pattern, alpha = -beta, still by 4.3 mm)."""
    pts = read_points(TABLE1)
    P1 = units.m_to_mm(pts.XYZ[:9])
    for k in (1, 2):
        Pk = units.m_to_mm(pts.XYZ[9 * k : 9 * k + 9])
        a, b = P1 - P1.mean(0), Pk - Pk.mean(0)
        U, _, Vt = np.linalg.svd(b.T @ a)
        D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        resid = np.linalg.norm(a @ R.T - b, axis=1)
        assert 2.0 < resid.max() < 2.5  # mm
        assert math.degrees(math.acos((np.trace(R) - 1) / 2)) == pytest.approx(15.44, abs=0.01)
        t = CALIBRATION_TILT * (1 if k == 1 else -1)
        miss = [np.linalg.norm(P1 @ rotation(np.array(s)).T - Pk, axis=1).max()
                for s in [(t, t), (-t, -t), (t, -t), (-t, t)]]
        assert min(miss[:2]) > 40.0 and min(miss) > 4.0
    # x+ and y+ at position 2 give non-orthogonal plate axes
    ex = units.m_to_mm(pts.XYZ[10]) / 120
    ey = units.m_to_mm(pts.XYZ[11]) / 120
    assert abs(ex @ ey) > 0.03
    # the Z value 22.864 = 120 sin(10.98 deg), not 120 sin(arctan 0.19) = 22.40
    assert math.degrees(math.asin(22.864 / 120)) == pytest.approx(10.98, abs=0.01)
    assert 120 * math.sin(CALIBRATION_TILT) == pytest.approx(22.40, abs=0.01)


# ---- bad input -----------------------------------------------------------------------
EXPECTED = json.loads((BAD / "expected.json").read_text())


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_files_give_their_message(name):
    path = BAD / name
    with pytest.raises(CalibrationError) as info:
        pts = read_points(path)
        calibrate(pts.uv, pts.XYZ, source=pts.source)
    msg = str(info.value)
    assert EXPECTED[name] in msg
    assert str(path) in msg and "\n" not in msg


def test_corpus_covers_every_file():
    assert set(EXPECTED) == {p.name for p in BAD.glob("*.csv")}


@pytest.mark.parametrize("name", ["coplanar.csv", "nan_value.csv", "missing_column.csv"])
def test_cli_bad_file_exit_code_2_one_line(name):
    r = CliRunner().invoke(main, ["calibrate", str(BAD / name)])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines() if hasattr(r, "stderr") else r.output.splitlines()
    assert len(lines) == 1 and EXPECTED[name] in lines[0]
    assert "Traceback" not in r.output


def test_cli_missing_file_and_bad_arguments():
    r = CliRunner().invoke(main, ["calibrate", "no/such/file.csv"])
    assert r.exit_code == 2 and "cannot read" in r.output
    r = CliRunner().invoke(main, ["calibrate"])
    assert r.exit_code == 2
    r = CliRunner().invoke(main, ["calibrate", str(TABLE1), "--simulate"])
    assert r.exit_code == 2


def test_cli_json_contract_on_table1():
    r = CliRunner().invoke(main, ["calibrate", str(TABLE1), "--robust", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout if hasattr(r, "stdout") else r.output)
    assert {"M", "inliers", "residuals_px", "rms_px"} <= set(out)
    M = np.array(out["M"])
    assert M.shape == (3, 4) and M[2, 3] == 1.0
    assert len(out["inliers"]) == 27 and len(out["residuals_px"]) == 27
    pts = read_points(TABLE1)
    res = calibrate(pts.uv, pts.XYZ, robust=True)
    np.testing.assert_allclose(M, units.projection_m_to_mm(res.M))  # printed in mm
    inl = np.array(out["inliers"])
    rms = np.sqrt(np.mean(np.square(np.array(out["residuals_px"])[inl])))
    assert out["rms_px"] == pytest.approx(rms)


def test_cli_text_report_names_rejected_rows():
    r = CliRunner().invoke(main, ["calibrate", str(TABLE1), "--robust"])
    assert r.exit_code == 0
    assert "REJECTED" in r.output and "x+ @1" in r.output and "rejected rows:" in r.output


# ---- the paper's procedure simulated ----------------------------------------------------
def test_simulated_three_tilt_calibration_recovers_the_camera():
    p = RigParams()
    a = simulate_calibration(p, seed=0)
    # 27 rows; a row goes only when inconsistent with the detections' own ~0.02 px noise
    assert len(a.result.inliers) == 27 and a.result.inliers.sum() >= 25
    assert np.all(a.result.significance[~a.result.inliers] < 0.01)
    assert a.result.rms_px < 0.1
    assert a.reproj_rms_px < 0.1
    assert a.locate_rms_mm < 0.05 and a.locate_max_mm < 0.2
    np.testing.assert_allclose(a.tilts[1], [CALIBRATION_TILT] * 2)
    b = simulate_calibration(p, seed=0)
    np.testing.assert_array_equal(a.result.M, b.result.M)  # same seed, same run


def test_end_to_end_on_rendered_frames_meets_the_issue_figures():
    """Calibrate from rendered marker frames (three tilts), then render, detect and locate
    the ball over +-120 mm at tilts up to +-10 deg (issue 3: <= 0.2 mm RMS, <= 0.5 mm
    max against the true centre); the paper's method (plate-surface plane, no bias
    correction) is millimetres off on the same frames."""
    from ballplate.vision.detect import BallDetector
    from ballplate.vision.localize import (
        ball_centre_world,
        locate_ball,
        locate_paper,
        world_to_plate,
    )
    from ballplate.vision.render import Renderer

    p = RigParams()
    cam = Camera.from_params(p)
    est = Camera(simulate_calibration(p, seed=3).result.M, cam.width, cam.height)
    pos, tilt = evaluation_grid(n_pos=4, n_tilt=3, tilt_max=math.radians(10.0), extent=0.12)
    ren, det = Renderer(cam, p, seed=4), BallDetector(cam, p)
    uv = np.array([det.detect(ren.render(tilt[i], pos[i])).uv for i in range(len(pos))])
    ok = np.all(np.isfinite(uv), axis=1)
    # every ball wholly in the image is found (the misses are off the image, at the
    # grid's corner (-120, -120) mm)
    B = ball_centre_world(p, tilt, pos)
    inside = [np.all((e - ax >= 0) & (e + ax <= (cam.width - 1, cam.height - 1)))
              for e, ax in (cam.sphere_ellipse(b, p.ball.radius)[:2] for b in B)]
    assert np.all(ok[np.array(inside)]) and ok.mean() > 0.8
    err = units.m_to_mm(np.linalg.norm(locate_ball(est, uv[ok], tilt[ok], p) - pos[ok], axis=1))
    assert np.sqrt(np.mean(err**2)) <= 0.2 and err.max() <= 0.5
    W = locate_paper(est.M, uv[ok], tilt[ok])
    paper = units.m_to_mm(np.linalg.norm(world_to_plate(p, tilt[ok], W)[:, :2] - pos[ok], axis=1))
    assert np.sqrt(np.mean(paper**2)) > 1.0


def test_cli_simulate_json():
    r = CliRunner().invoke(main, ["calibrate", "--simulate", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert {"M", "inliers", "residuals_px", "rms_px", "error_vs_true"} <= set(out)
    assert out["error_vs_true"]["localisation_rms_mm"] < 0.05


# ---- lens distortion -----------------------------------------------------------------------
def test_undistorted_pixels_calibrate_to_the_pinhole_camera():
    rng = np.random.default_rng(6)
    K = np.array([[1200.0, 0, 330], [0, 1190, 250], [0, 0, 1]])
    pin = random_camera(rng)
    dec = pin.decompose()
    pin = Camera.from_krt(K, dec.R, dec.t)
    dist = np.array([-0.25, 0.08, 5e-4, -3e-4, 0.0])
    cam = Camera.from_krt(K, dec.R, dec.t, dist=dist)
    X = random_points(rng, 40)
    uv = cam.project(X)
    assert np.abs(uv - pin.project(X)).max() > 1.0  # distortion matters
    M = dlt(undistort_pixels(uv, K, dist), X)
    assert np.abs(M - pin.M).max() / np.abs(pin.M).max() < 1e-6
