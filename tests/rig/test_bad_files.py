"""Files a user edits or copies around (issue 11, item 10): calibration JSONs that are not
cameras, byte-order marks from editors and spreadsheets, a run folder that cannot be
written."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.errors import RigFileError
from ballplate.model.params import PAPER_M_MM, RigParams
from ballplate.rig.record import load_log
from ballplate.rig.rigfile import load_calibration, load_rig

BOM = b"\xef\xbb\xbf"


# ---- calibration JSON ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("M", "needle"),
    [
        (np.zeros((3, 4)), "'M' is all zeros"),
        (np.array(PAPER_M_MM) * [[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0]], "m34 = 0"),
        (np.array([[1, 2, 3, 4], [2, 4, 6, 8], [0, 0, 1, 1]], float), "'M' is singular"),
    ],
)
def test_a_calibration_that_is_not_a_camera_is_one_line_naming_the_file(tmp_path, M, needle):
    p = tmp_path / "calib.json"
    p.write_text(json.dumps({"M": M.tolist()}))
    with _no_warnings():
        with pytest.raises(RigFileError) as info:
            load_calibration(p)
    msg = str(info.value)
    assert str(p) in msg and needle in msg and "\n" not in msg
    rig = tmp_path / "lab.toml"
    rig.write_text('[camera]\ncalibration = "calib.json"\n')
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--quiet", "--duration", "1"])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and str(p) in lines[0] and needle in lines[0]
    assert "Warning" not in r.output


class _no_warnings:
    """Fails the test if the block issues any warning (numpy's divide-by-zero one)."""

    def __enter__(self):
        import warnings

        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("error")
        return self

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


# ---- byte-order marks ------------------------------------------------------------------------
def test_rig_and_parameter_files_with_a_byte_order_mark_are_read(tmp_path):
    params = tmp_path / "params.toml"
    params.write_bytes(BOM + b"[ball]\nradius = 0.021\n")
    assert RigParams.load_toml(params).ball.radius == 0.021
    rig = tmp_path / "lab.toml"
    rig.write_bytes(BOM + b'[controller]\nname = "pid"\nparams = "params.toml"\n'
                    b"target_mm = [40, -20]\n")
    cfg = load_rig(rig)
    assert cfg.controller.name == "pid" and cfg.controller.target == (0.04, -0.02)
    assert cfg.params().ball.radius == 0.021
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig), "--out", str(out), "--quiet",
                                  "--duration", "1"])
    assert r.exit_code == 0, r.output


def test_plot_reads_a_log_with_a_byte_order_mark_and_crlf_lines(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--out", str(out), "--quiet", "--duration", "1"])
    assert r.exit_code == 0, r.output
    before = load_log(out)
    log = out / "log.csv"
    log.write_bytes(BOM + log.read_bytes().replace(b"\n", b"\r\n"))  # saved by a spreadsheet
    for f in out.glob("*.png"):
        f.unlink()
    r = CliRunner().invoke(main, ["plot", str(out)])
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and (out / "path.png").exists()
    after = load_log(out)
    assert set(after) == set(before) and len(after["t_s"]) == len(before["t_s"]) == 50
    np.testing.assert_array_equal(after["t_s"], before["t_s"])
    summary = out / "summary.json"
    summary.write_bytes(BOM + summary.read_bytes())
    assert CliRunner().invoke(main, ["plot", str(out)]).exit_code == 0


def test_plot_into_a_folder_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--out", str(out), "--quiet", "--duration", "1"])
    assert r.exit_code == 0, r.output
    import matplotlib.figure

    def refuse(self, path, *args, **kwargs):  # what the OS says in a read-only folder
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    # as root a read-only folder is still writable: the OS's refusal is raised instead
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", refuse)
    r = CliRunner().invoke(main, ["plot", str(out)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0] and "cannot be written" in lines[0]
    assert "Permission denied" in lines[0] and "PermissionError" not in lines[0]


def test_plot_into_a_read_only_folder(tmp_path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders (the monkeypatched test covers it)")
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--out", str(out), "--quiet", "--duration", "1"])
    assert r.exit_code == 0, r.output
    out.chmod(0o555)
    try:
        r = CliRunner().invoke(main, ["plot", str(out)])
    finally:
        out.chmod(0o755)
    assert r.exit_code == 2 and "cannot be written" in r.output
