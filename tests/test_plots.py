"""Figures (ballplate.plots): each writes a readable PNG from the data it is given."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.image import imread  # noqa: E402

from ballplate import plots  # noqa: E402
from ballplate.model.params import RigParams  # noqa: E402
from ballplate.model.sim import simulate_tilt  # noqa: E402
from ballplate.rig.record import RunRecorder  # noqa: E402


def _is_png_picture(path) -> bool:
    img = imread(path)
    # a real figure: not blank (several distinct grey levels)
    return img.ndim == 3 and img.shape[0] > 100 and np.unique(img[..., 0]).size > 10


def test_plot_sim_result_writes_a_figure(tmp_path):
    params = RigParams().ideal()
    res = simulate_tilt(params, lambda t: ((0.0, 0.01), (0.0, 0.0), (0.0, 0.0)), 0.5)
    out = plots.plot_sim_result(res, tmp_path / "sim.png")
    assert _is_png_picture(out)


def test_plot_run_draws_the_three_run_folder_figures(tmp_path):
    rec = RunRecorder(tmp_path / "run", plots=False)
    for k in range(50):
        t = 0.02 * k
        rec.write({"t_s": t, "x_m": 0.001 * k, "y_m": -0.0005 * k, "x_meas_m": 0.001 * k,
                   "y_meas_m": -0.0005 * k, "x_ref_m": 0.05, "y_ref_m": -0.025,
                   "alpha_rad": 0.001, "beta_rad": -0.002, "alpha_cmd_rad": 0.0,
                   "beta_cmd_rad": 0.0})
    rec.close({"ok": True})
    files = plots.plot_run(tmp_path / "run")
    assert sorted(p.name for p in files) == ["path.png", "tilt_t.png", "xy_t.png"]
    assert all(_is_png_picture(p) for p in files)


def test_plot_run_on_an_empty_log_writes_nothing(tmp_path):
    rec = RunRecorder(tmp_path / "empty", plots=False)
    rec.close(None)
    assert plots.plot_run(tmp_path / "empty") == []
