"""Plots (matplotlib, imported inside each function so importing this module is cheap).

Several modules add their figures here, one function each.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ballplate import units


# ---- run folders ----------------------------------------------------------------------------
def plot_run(run_dir: str | Path) -> list[Path]:
    """Draw a run folder's plots from its ``log.csv``; returns the files written.

    See :func:`plot_loop_result`; the log is read from disk
    (``ballplate.results.RunResult.from_run_dir``), every k-th row of a long run.
    """
    from ballplate.results import RunResult

    return plot_loop_result(RunResult.from_run_dir(run_dir), run_dir,
                            plate_half_width=_plate_half_width(Path(run_dir)))


def _plate_half_width(run_dir: Path) -> float:
    """The plate half-width of a run folder's ``config.toml`` (``[params.plate]``), m;
    the paper's rig's when the folder does not say."""
    import tomllib

    from ballplate.model.params import PlateParams

    try:
        cfg = tomllib.loads((run_dir / "config.toml").read_text(encoding="utf-8-sig"))
        return float(cfg["params"]["plate"]["half_width"])
    except (OSError, KeyError, TypeError, ValueError, tomllib.TOMLDecodeError):
        return PlateParams().half_width


def plot_loop_result(result, out_dir: str | Path, max_points: int = 5000,
                     plate_half_width: float | None = None) -> list[Path]:
    """Draw a closed-loop run or a session into ``out_dir``; returns the files written.

    ``path.png``: the ball's path on the plate (measured, and true in
    simulation) with the reference; ``xy_t.png``: x and y against time;
    ``tilt_t.png``: the plate tilts (encoder, and true in simulation) and the
    commanded references against time.  Millimetres and degrees on the axes.
    ``plate_half_width`` (m, default the paper's rig's) draws the plate's edge
    on the path.  The folder is created if missing.  A signal the result lacks, or that is
    NaN throughout, is left out; a run of more than ``max_points`` rows is drawn
    from every k-th row (bounded memory: a 10 s run at 50 frames/s has 500).
    Nothing is drawn for a run without rows.
    """
    # Figures of their own (not pyplot's: importing pyplot costs ~0.5 s of a run's
    # start-up); saving draws them with Agg, as pyplot's Agg backend would
    from matplotlib.figure import Figure

    run_dir = Path(out_dir)
    n = len(result)
    if n == 0 or "t_s" not in result:
        return []
    run_dir.mkdir(parents=True, exist_ok=True)
    wanted = ["t_s", "x_meas_m", "y_meas_m", "x_m", "y_m", "x_est_m", "y_est_m", "x_ref_m",
              "y_ref_m"] + [f"{a}{s}_rad" for a in ("alpha", "beta")
                            for s in ("", "_true", "_cmd")]
    log = result.read([c for c in wanted if c in result], every=-(-n // max(1, max_points)))
    t = log["t_s"]
    mm = units.MM_PER_M
    deg = units.DEG_PER_RAD
    out: list[Path] = []

    def series(name: str) -> np.ndarray | None:
        v = log.get(name)
        return None if v is None or not np.any(np.isfinite(v)) else v

    meas = (series("x_meas_m"), series("y_meas_m"))
    true = (series("x_m"), series("y_m"))
    est = (series("x_est_m"), series("y_est_m"))
    ref = (series("x_ref_m"), series("y_ref_m"))

    fig = Figure(figsize=(5.2, 5.0))
    ax = fig.subplots()
    for (xs, ys), label in ((meas, "measured"), (true, "true"), (ref, "reference")):
        if xs is not None and ys is not None:
            ax.plot(xs * mm, ys * mm, label=label, **_STYLE[label])
    if ref[0] is not None:
        ax.plot(ref[0][-1] * mm, ref[1][-1] * mm, "r+", ms=14, mew=2)
    if plate_half_width is None:
        from ballplate.model.params import PlateParams

        plate_half_width = PlateParams().half_width
    h = plate_half_width * mm
    ax.plot([-h, h, h, -h, -h], [-h, -h, h, h, -h], color="0.6", lw=1.5, label="plate edge")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Ball path on the plate")
    out.append(_save(fig, run_dir / "path.png"))

    def scaled(v, k):
        return None if v is None else v * k

    out.append(_time_figure(t, [
        (f"{name} (mm)", [(label, scaled(pair[i], mm), _STYLE[label])
                          for pair, label in ((meas, "measured"), (est, "estimate"),
                                              (true, "true"), (ref, "reference"))])
        for i, name in enumerate(("x", "y"))], run_dir / "xy_t.png"))
    out.append(_time_figure(t, [
        (f"{name} (deg)", [("encoder", scaled(series(f"{name}_rad"), deg), _STYLE["encoder"]),
                           ("true", scaled(series(f"{name}_true_rad"), deg),
                            {**_STYLE["true"], "lw": 0.8}),
                           ("command", scaled(series(f"{name}_cmd_rad"), deg),
                            _STYLE["command"])])
        for name in ("alpha", "beta")], run_dir / "tilt_t.png"))
    return out


_STYLE = {
    "measured": dict(ls="", marker=".", ms=2, color="tab:blue"),
    "estimate": dict(lw=0.8, color="tab:green"),
    "true": dict(lw=1.0, color="k"),
    "reference": dict(lw=1.0, ls="--", color="tab:red"),
    "encoder": dict(lw=1.0, color="tab:blue"),
    "command": dict(lw=1.0, ls="--", color="tab:red"),
}
"""Line style of each signal in the run-folder plots."""


def _time_figure(t: np.ndarray, panels, path: Path) -> Path:
    """Stacked panels against time: ``panels = [(ylabel, [(label, values, style), ...])]``.

    A signal whose values are None (not in the log) is left out.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 5))
    axes = fig.subplots(len(panels), 1, sharex=True)
    for ax, (ylabel, lines) in zip(axes, panels, strict=True):
        for label, v, style in lines:
            if v is not None:
                ax.plot(t, v, label=label, **style)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    if fig.canvas.manager is not None:  # a pyplot figure: let pyplot forget it
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path


# ---- positioning experiments, paper Fig. 6 ------------------------------------------------
def plot_positioning(runs, path: str | Path, title: str = "") -> Path:
    """Fig. 6-style figure of closed-loop runs: x and y against time, and the path on the plate.

    Parameters
    ----------
    runs : list of ballplate.experiments.RunOutcome
        Each with ``result`` (a closed-loop ``ballplate.results.RunResult``) and
        ``target`` (m).
    path : str or Path
        PNG file to write.
    title : str
        Figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    mm = units.MM_PER_M
    fig = plt.figure(figsize=(11, 5.2))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.6, 1.0))
    ax_x = fig.add_subplot(gs[0, 0])
    ax_y = fig.add_subplot(gs[1, 0], sharex=ax_x)
    ax_p = fig.add_subplot(gs[:, 1])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, run in enumerate(runs):
        res = run.result
        c = colors[i % len(colors)]
        t = res.t
        true, meas, ref = res.xy(), res.xy("meas"), res.xy("ref")
        lab = f"({run.target[0] * mm:.0f}, {run.target[1] * mm:.0f}) mm"
        for ax, k in ((ax_x, 0), (ax_y, 1)):
            ax.plot(t, true[:, k] * mm, color=c, lw=1.2, label=f"true, target {lab}")
            ax.plot(t, meas[:, k] * mm, color=c, ls="", marker=".", ms=1.5, alpha=0.5)
            ax.plot(t, ref[:, k] * mm, color=c, ls="--", lw=0.8)
        ax_p.plot(true[:, 0] * mm, true[:, 1] * mm, color=c, lw=1.0)
        ax_p.plot(ref[:, 0] * mm, ref[:, 1] * mm, color=c, ls="--", lw=0.8)
        ax_p.plot(run.target[0] * mm, run.target[1] * mm, "+", color=c, ms=14, mew=2)
        ax_p.plot(run.start[0] * mm, run.start[1] * mm, "o", color=c, ms=4)
    ax_x.set_ylabel("x (mm)")
    ax_y.set_ylabel("y (mm)")
    ax_y.set_xlabel("t (s)")
    ax_x.legend(loc="best", fontsize=7)
    ax_p.set_xlabel("x (mm)")
    ax_p.set_ylabel("y (mm)")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_title("path on the plate (+ target, o start, -- reference)", fontsize=9)
    for ax in (ax_x, ax_y, ax_p):
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))


# ---- simulator runs ---------------------------------------------------------------------
def plot_sim_result(result, path: str | Path, max_points: int = 20000) -> Path:
    """Plot a plant rollout: ball position, plate tilt and the ball's path.

    Parameters
    ----------
    result : ballplate.results.RunResult
        A rollout (``simulate_voltage`` or ``simulate_tilt``, kind ``"plant"``).
    path : str or Path
        Image file to write (PNG).  Millimetres and degrees on the axes.
    max_points : int
        At most this many samples per line (every k-th sample of a longer rollout).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = [n for n in ("t", "x", "y", "alpha", "beta", "measured_alpha", "measured_beta")
             if n in result]
    s = result.read(names, every=-(-len(result) // max(1, max_points)))
    t = s["t"]
    fig, (ax_x, ax_t, ax_p) = plt.subplots(1, 3, figsize=(13, 4))
    ax_x.plot(t, units.m_to_mm(s["x"]), label="x")
    ax_x.plot(t, units.m_to_mm(s["y"]), label="y")
    ax_x.set_xlabel("t (s)")
    ax_x.set_ylabel("ball position (mm)")
    ax_t.plot(t, units.rad_to_deg(s["alpha"]), label="alpha (true)")
    ax_t.plot(t, units.rad_to_deg(s["beta"]), label="beta (true)")
    if "measured_alpha" in s:
        for name in ("alpha", "beta"):
            ax_t.plot(t, units.rad_to_deg(s[f"measured_{name}"]), ls="--", lw=0.8,
                      label=f"{name} (encoder)")
    ax_t.set_xlabel("t (s)")
    ax_t.set_ylabel("plate tilt (deg)")
    ax_p.plot(units.m_to_mm(s["x"]), units.m_to_mm(s["y"]))
    ax_p.plot(units.m_to_mm(s["x"][0]), units.m_to_mm(s["y"][0]), "o", ms=4)
    params = result.meta.get("params")
    if params is not None:  # the plate's outline (a rollout read back from a CSV has no params)
        half = units.m_to_mm(params.plate.half_width)
        ax_p.plot([-half, half, half, -half, -half], [-half, -half, half, half, -half], "k-",
                  lw=0.8)
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("x (mm)")
    ax_p.set_ylabel("y (mm)")
    ax_p.set_title(f"path on the plate (status: {result.status})", fontsize=9)
    for ax in (ax_x, ax_t):
        ax.legend(loc="best", fontsize=7)
    for ax in (ax_x, ax_t, ax_p):
        ax.grid(True, alpha=0.3)
    return _save(fig, Path(path))


def plot_comparison(result, paths, path: str | Path) -> Path:
    """The controller comparison (``ballplate.experiments.compare``): the trajectories'
    paths of the first seed, one panel each, and the tracking RMS per controller.

    Parameters
    ----------
    result : ballplate.experiments.CompareResult
    paths : dict
        ``{(controller, trajectory): (n, 2) true positions, m}``.
    path : str or Path
        PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ballplate.experiments import COMPARE_TRAJECTORIES

    mm = units.MM_PER_M
    keys = [s.split(":")[0] for s in COMPARE_TRAJECTORIES]
    fig, axes = plt.subplots(1, len(keys) + 1, figsize=(4.0 * (len(keys) + 1), 4.0))
    for ax, key, spec in zip(axes, keys, COMPARE_TRAJECTORIES, strict=False):
        for c in result.controllers:
            xy = paths.get((c, key))
            if xy is not None:
                ax.plot(xy[:, 0] * mm, xy[:, 1] * mm, lw=0.8, label=c)
        ax.set_title(spec, fontsize=9)
        ax.set_xlabel("x (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("y (mm)")
    axes[0].legend(fontsize=8)
    ax = axes[-1]
    width = 0.8 / max(1, len(result.controllers))
    for i, c in enumerate(result.controllers):
        vals = [result.median(c, f"{k}_rms_mm") or 0.0 for k in keys]
        ax.bar(np.arange(len(keys)) + i * width, vals, width, label=c)
    ax.set_xticks(np.arange(len(keys)) + width * (len(result.controllers) - 1) / 2, keys)
    ax.set_ylabel("tracking RMS (mm), time-aligned")
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, Path(path))

# ---- calibration --------------------------------------------------------------------------
def plot_uncertainty(umap, path: str | Path, title: str = "") -> Path:
    """The 1-sigma localisation error map of a calibration
    (``ballplate.vision.uncertainty.UncertaintyMap``) over the plate, mm, as a colour map
    with the worst and RMS values in the title; returns the file written."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    mm = units.MM_PER_M
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    x, y = umap.x * mm, umap.y * mm
    half = (x[1] - x[0]) / 2 if len(x) > 1 else 1.0
    im = ax.imshow(umap.sigma * mm, origin="lower", cmap="viridis",
                   extent=(x[0] - half, x[-1] + half, y[0] - half, y[-1] + half))
    fig.colorbar(im, ax=ax, label="1-sigma localisation error (mm)")
    ax.set_xlabel("x on the plate (mm)")
    ax.set_ylabel("y on the plate (mm)")
    ax.set_title((title + "\n" if title else "")
                 + f"worst {umap.worst_mm:.3f} mm, RMS {umap.rms_mm:.3f} mm "
                 f"(tilts up to {units.rad_to_deg(umap.tilt_max):.0f} deg)", fontsize=9)
    return _save(fig, Path(path))


# ---- system identification (ballplate identify) -------------------------------------------
def plot_identification(ident, out_dir: str | Path) -> list[Path]:
    """The fits of ``ballplate.identify.identify``: identify_inner.png (encoder tilt and
    the fitted model per axis), identify_latency.png (the delay profile),
    identify_rolls.png (ball acceleration against tilt, with the fitted eq. 4 line)."""
    import matplotlib.pyplot as plt

    out, paths, d = Path(out_dir), [], ident.data
    if d.get("inner"):
        fig, axes = plt.subplots(len(d["inner"]), 1, figsize=(7, 5), sharex=False)
        for ax, r in zip(np.atleast_1d(axes), d["inner"], strict=True):
            t = r["t"] - r["t"][0]
            ax.plot(t, units.rad_to_deg(r["measured"]), ".", ms=3, label="encoder")
            ax.plot(t, units.rad_to_deg(r["model"]), "-", lw=1, label="fitted model")
            ax.set_ylabel(f"{'alpha beta'.split()[r['axis']]} (deg)")
            ax.grid(True, alpha=0.3)
        np.atleast_1d(axes)[0].legend(fontsize=8)
        np.atleast_1d(axes)[-1].set_xlabel("t (s)")
        paths.append(_save(fig, out / "identify_inner.png"))
    if d.get("delay") is not None:
        dl = d["delay"]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(units.s_to_ms(dl.grid), dl.rss / np.min(dl.rss), "-")
        ax.axvline(units.s_to_ms(dl.delay.value), color="k", lw=0.8)
        ax.set_xlabel("delay (ms)")
        ax.set_ylabel("residual / minimum")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        paths.append(_save(fig, out / "identify_latency.png"))
    rolls = d.get("rolls")
    if rolls and rolls["accel"] and d.get("roll_fit") is not None:
        rf = d["roll_fit"]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        u = np.array(rolls["tilt"])
        ax.errorbar(units.rad_to_deg(u), rolls["accel"], yerr=1.96 * np.array(rolls["sd"]),
                    fmt="o", label="roll tests")
        uu = np.linspace(u.min(), u.max(), 2)
        ax.plot(units.rad_to_deg(uu), rf.gain.value * uu, "-",
                label=f"K = {rf.gain.value:.3f} m/s^2/rad")
        ax.set_xlabel("tilt (deg)")
        ax.set_ylabel("acceleration (m/s^2)")
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
        paths.append(_save(fig, out / "identify_rolls.png"))
    return paths
