"""Command-line interface: ``ballplate <command>``.

Errors the user can fix print one line on stderr and exit with code 2; runtime
failures exit 1; no traceback reaches the user.
"""

from __future__ import annotations

import os

import click

from ballplate import __version__
from ballplate.errors import RecordWriteError
from ballplate.errors import UserError as BallplateUserError


class UserError(click.ClickException):
    """A one-line, user-fixable error: exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"ballplate: error: {self.message}", err=True)


class RuntimeFailure(click.ClickException):
    """A failure at run time (device gone, run aborted): exit code 1, one line."""

    exit_code = 1

    def show(self, file=None) -> None:
        click.echo(f"ballplate: failed: {self.message}", err=True)


class RegisteredName(click.ParamType):
    """A name in one of ``ballplate.registry``'s registries, checked when the command line is
    parsed; the registry is imported only then (``ballplate --help`` stays fast).

    Parameters
    ----------
    registry : str
        ``"controllers"``, ``"cameras"`` or ``"boards"``.
    """

    def __init__(self, registry: str) -> None:
        self.registry = registry
        self.name = registry.rstrip("s")

    def _registry(self):
        import ballplate.registry

        return getattr(ballplate.registry, self.registry)

    def get_metavar(self, param, ctx=None) -> str:
        reg = self._registry()
        return "[" + "|".join(reg.names() + reg.families()) + "]"

    def convert(self, value, param, ctx):
        from ballplate.errors import RegistryError

        reg = self._registry()
        try:
            reg.spec(value)
        except RegistryError as exc:
            self.fail(str(exc), param, ctx)
        return value


CONTROLLER = RegisteredName("controllers")
"""``--controller``: a registered controller (``ballplate.registry.controllers``)."""

# click >= 8.2 raises this for a group run without a command; its help text stays as it is
_NO_ARGS_HELP = getattr(click.exceptions, "NoArgsIsHelpError", ())


def _one_line_usage(exc: click.UsageError) -> UserError:
    """click's usage error (missing option, bad value, unknown command) as one line."""
    path = exc.ctx.command_path if exc.ctx is not None else "ballplate"
    sub = path.partition(" ")[2]
    return UserError(f"{sub + ': ' if sub else ''}{exc.format_message()} (see '{path} --help')")


class _Group(click.Group):
    """Turns ballplate's input errors into exit 2 and other failures into exit 1,
    one line each, never a traceback (set BALLPLATE_DEBUG=1 to see it).  click's
    own usage errors become one line too (exit 2), instead of usage + hint + error."""

    def make_context(self, info_name, args, parent=None, **extra) -> click.Context:
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except _NO_ARGS_HELP:
            raise
        except click.UsageError as exc:
            raise _one_line_usage(exc) from None

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except click.exceptions.Exit:
            raise
        except _NO_ARGS_HELP:
            raise
        except click.UsageError as exc:
            raise _one_line_usage(exc) from None
        except (click.ClickException, click.Abort, KeyboardInterrupt):
            raise
        except Exception as exc:
            if os.environ.get("BALLPLATE_DEBUG"):
                raise
            if isinstance(exc, BallplateUserError):
                raise UserError(str(exc)) from None
            if isinstance(exc, FileNotFoundError):
                raise UserError(f"{exc.filename}: no such file") from None
            if isinstance(exc, RecordWriteError):  # its message names the file and the reason
                raise RuntimeFailure(str(exc)) from None
            raise RuntimeFailure(f"{type(exc).__name__}: {exc}") from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ballplate")
def main() -> None:
    """Ball-and-plate positioning control with visual feedback.

    \b
    Examples:
      ballplate demo                       # the whole loop on the simulator
      ballplate calibrate data/table1.csv  # DLT calibration from a CSV
    """


# ---- commands are added below, one block each --------------------------------


# ---- calibrate ---------------------------------------------------------------------------
@main.command("calibrate",
              short_help="DLT camera calibration (eq. 7-10) from a CSV, or --simulate.")
@click.argument("points", required=False)
@click.option("--robust", is_flag=True, help="Find outlier rows and refit on the inliers.")
@click.option("--simulate", is_flag=True,
              help="Run the paper's three-tilt procedure on rendered frames instead.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--threshold", type=float, default=None,
              help="Fixed rejection threshold, px (default: a row goes when inconsistent "
                   "with the noise estimated from the data, at 1 %); POINTS.csv only.")
@click.option("--params", "params_file", default=None,
              help="Rig parameter TOML for --simulate (default: the paper's rig).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the robust fit's random samples and of --simulate's noise.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help="Calibrate this rig through its backends (the plate's markers at a grid "
                   "of tilts) and store the result in its [calibration] section.")
@click.option("--check", is_flag=True,
              help="With --rig: verify the stored calibration on the current camera.")
@click.option("--poses", type=click.IntRange(min=2, max=7), default=3, show_default=True,
              help="With --rig: an N x N grid of plate tilts over +-9 deg.")
@click.option("--frames", type=click.IntRange(min=1, max=50), default=4, show_default=True,
              help="With --rig: frames averaged at each tilt.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="With --rig: folder for calibration.json and uncertainty.png "
                   "(default runs/<timestamp>-calibrate).")
def calibrate_cmd(points, robust, simulate, as_json, threshold, params_file, seed, rig_path,
                  check, poses, frames, out_dir) -> None:
    """DLT camera calibration (paper eq. 7-10) from a CSV of correspondences.

    POINTS.csv has a header with columns u,v,X,Y,Z (px, mm); other columns
    (e.g. label, position) are allowed and shown in the report.  Prints M
    (acting on mm, m34 = 1), each row's reprojection residual and the rows
    rejected (--robust) or suspect.

    \b
    Examples:
      ballplate calibrate data/table1.csv --robust
      ballplate calibrate points.csv --json
      ballplate calibrate --simulate
      ballplate calibrate --rig lab.toml           # calibrate, store in lab.toml
      ballplate calibrate --rig lab.toml --check   # does the stored one still hold?
    """
    import json

    from ballplate.rig.record import json_safe
    from ballplate.vision.calibrate import (
        CalibrationError,
        calibrate,
        read_points,
        simulate_calibration,
    )

    if check and rig_path is None:
        raise UserError("--check needs --rig PATH (the rig whose stored calibration to verify)")
    if rig_path is not None:
        if simulate or points is not None or params_file:
            raise UserError("--rig calibrates the rig itself: leave out POINTS.csv, --simulate "
                            "and --params")
        if threshold is not None and not threshold > 0:
            raise UserError(f"--threshold {threshold}: must be a positive number of pixels")
        _calibrate_rig(rig_path, check, as_json, threshold, seed, poses, frames, out_dir)
        return
    if simulate == (points is not None):
        raise UserError("give either POINTS.csv or --simulate (one of them)")
    if threshold is not None and not threshold > 0:
        raise UserError(f"--threshold {threshold}: must be a positive number of pixels")
    if threshold is not None and simulate:  # simulate_calibration has no threshold to set
        raise UserError("--threshold is used with POINTS.csv only")
    try:
        if simulate:
            from ballplate.model.params import RigParams

            params = RigParams.load_toml(params_file) if params_file else RigParams()
            sim = simulate_calibration(params, seed=seed, robust=True)
            res, extra, rows = sim.result, sim.to_dict()["error_vs_true"], sim.points
            source = "the simulated three-tilt procedure"
        else:
            if params_file:
                raise UserError("--params is used with --simulate only")
            pts = read_points(points)
            res = calibrate(pts.uv, pts.XYZ, robust=robust, threshold_px=threshold,
                            labels=pts.labels, source=pts.source, seed=seed)
            extra, rows, source = None, pts, points
    except (CalibrationError, BallplateUserError) as exc:
        raise UserError(str(exc)) from None
    if as_json:
        out = res.to_dict()
        out["labels"] = list(res.labels)
        out["threshold_px"] = res.threshold_px
        if extra is not None:
            out["error_vs_true"] = extra
        click.echo(json.dumps(json_safe(out), allow_nan=False))
        return
    _print_calibration(res, rows, source, robust or simulate, extra)


def _calibrate_rig(rig_path, check, as_json, threshold, seed, poses, frames, out_dir) -> None:
    """``calibrate --rig`` (and ``--check``): the procedure through the rig's backends."""
    import json
    import math
    import sys

    from ballplate.errors import CalibrationError
    from ballplate.rig.calibration import calibrate_rig, check_calibration, tilt_grid
    from ballplate.rig.record import json_safe
    from ballplate.rig.rigfile import CalibrationConfig, load_rig, save_calibration
    from ballplate.rig.session import open_rig
    from ballplate.vision.camera import Camera

    rig = load_rig(rig_path)
    params = rig.params()
    stored = rig.calibration
    if check and not stored.stored:
        raise UserError(f"{rig_path}: no calibration stored in [calibration]; run "
                        f"`ballplate calibrate --rig {rig_path}` first")
    # the camera to start from (where to look) or to check: the stored calibration, else
    # the parameters' (a real rig's calibration file or eq. 10)
    cam = (stored.camera(params.camera.width, params.camera.height) if stored.stored else
           Camera(params.camera.matrix, params.camera.width, params.camera.height))
    if not as_json:
        click.echo(f"{'checking' if check else 'calibrating'} {rig_path}: take the ball off the "
                   "plate; the plate tilts to each pose in turn", err=True)
    opened = open_rig(_with_start(rig, rig.controller.start), seed=seed, params=params)
    try:
        if check:
            res = check_calibration(opened.source, opened.actuator, params, cam)
        else:
            cal = calibrate_rig(opened.source, opened.actuator, params, cam,
                                tilts=tilt_grid(poses), frames=frames, threshold_px=threshold)
    except CalibrationError as exc:
        click.echo(f"ballplate: failed: {exc}", err=True)
        sys.exit(1)
    finally:
        opened.close()
    if check:
        holds = res.found == res.expected and res.max_px <= 3.0
        if as_json:
            click.echo(json.dumps(json_safe({**res.to_dict(), "holds": holds}),
                                  allow_nan=False))
        else:
            click.echo(f"stored calibration of {rig_path} against the current camera: "
                       f"{res.found} of {res.expected} markers found; residual "
                       f"{res.rms_px:.3f} px RMS, {res.max_px:.3f} px max (about "
                       f"{res.rms_mm:.3f} mm RMS, {res.max_mm:.3f} mm max on the plate)")
            click.echo("the calibration holds" if holds else
                       "the calibration does NOT hold (the camera moved?): run "
                       f"`ballplate calibrate --rig {rig_path}`")
        if not holds:
            sys.exit(1)
        return
    r, u = cal.result, cal.uncertainty
    folder = _out_folder(out_dir, "calibrate")
    folder.mkdir(parents=True, exist_ok=True)
    _write_json(folder / "calibration.json", json_safe(cal.to_dict()))
    from ballplate.plots import plot_uncertainty

    plot_uncertainty(u, folder / "uncertainty.png", title=f"calibration of {rig_path}")
    from ballplate import units

    pin = cal.pinhole
    model = {} if pin is None else {"model": "pinhole", "K_px": tuple(map(tuple, pin.K.tolist())),
                                    "dist": tuple(float(v) for v in pin.dist)}
    new = CalibrationConfig(
        M_mm=tuple(map(tuple, units.projection_m_to_mm(cal.camera.M).tolist())), **model,
        sigma_px=float(r.sigma_px), rms_px=float(r.rms_px), poses=len(cal.tilts),
        markers=int(r.inliers.sum()), uncertainty_rms=u.rms_mm / 1e3,
        uncertainty_worst=u.worst_mm / 1e3, accuracy=stored.accuracy)
    save_calibration(rig_path, new)
    poor = 3.0 * u.worst_mm > stored.accuracy * 1e3
    if as_json:
        click.echo(json.dumps(json_safe({**cal.to_dict(), "folder": str(folder),
                                         "poor": poor}), allow_nan=False))
    else:
        _print_calibration(r, cal.points, f"{rig_path} ({len(cal.tilts)} tilts, {frames} "
                           "frames each)", True, None)
        click.echo(f"1-sigma localisation error the calibration implies: {u.rms_mm:.4f} mm "
                   f"RMS, {u.worst_mm:.4f} mm worst (plate +-120 mm, tilts up to "
                   f"{math.degrees(u.tilt_max):.0f} deg); map in {folder / 'uncertainty.png'}")
        if cal.choice is not None:
            h = cal.choice.held_out_px
            click.echo(f"model: {cal.model} (held-out error, one pose left out at a time: DLT "
                       f"{h['dlt']:.3f} px, pinhole with lens distortion {h['pinhole']:.3f} px)")
        click.echo(f"stored in [calibration] of {rig_path}")
    if poor:
        click.echo(f"ballplate: warning: the calibration is too poor for the rig's accuracy "
                   f"target: 3 x {u.worst_mm:.3f} mm > calibration.accuracy_mm = "
                   f"{stored.accuracy * 1e3:g} mm; add poses or frames, check the focus and "
                   "the lighting", err=True)


def _cell(x: float, width: int, prec: int) -> str:
    """``x`` right-aligned in ``width`` characters: fixed-point with ``prec`` decimals, or
    in exponent form when that does not fit (a column stays a column for any value)."""
    s = f"{x:{width}.{prec}f}"
    return s if len(s) <= width else f"{x:{width}.{max(width - 7, 1)}g}"


def _print_calibration(res, rows, source, robust, extra) -> None:
    from ballplate import units

    M = units.projection_m_to_mm(res.M)
    n = len(res.inliers)
    click.echo(f"M (acting on mm, m34 = 1) from {n} rows of {source}:")
    for r in M:
        click.echo("  [" + " ".join(_cell(x, 14, 6) for x in r) + " ]")
    click.echo("")
    click.echo(f"{'row':>4}  {'label':<10} {'u':>8} {'v':>8} {'X':>9} {'Y':>9} {'Z':>9}"
               f" {'resid_px':>9} {'p':>7}  status")
    for i in range(n):
        if rows is not None:
            u, v = rows.uv[i]
            X, Y, Z = units.m_to_mm(rows.XYZ[i])
            coords = (f"{_cell(u, 8, 2)} {_cell(v, 8, 2)} {_cell(X, 9, 3)} {_cell(Y, 9, 3)} "
                      f"{_cell(Z, 9, 3)}")
        else:
            coords = " " * 48
        suspect = res.suspect
        if not res.inliers[i]:
            status = "REJECTED"
        elif suspect[i]:
            status = "suspect"
        else:
            status = "ok"
        p = res.significance[i] if res.significance is not None else float("nan")
        click.echo(f"{i + 1:>4}  {res.labels[i]:<10} {coords} "
                   f"{_cell(res.residuals_px[i], 9, 2)} {p:7.3g}  {status}")
    click.echo("")
    click.echo(f"rms over {int(res.inliers.sum())} inliers: {res.rms_px:.3f} px; noise "
               f"sigma from the data {res.sigma_px:.3f} px; threshold {res.threshold_px:.2f} px")
    click.echo("(p: the chance that a row consistent with that noise lies this far out)")
    bad = [i for i in range(n) if not res.inliers[i]]
    sus = [i for i in range(n) if res.inliers[i] and suspect[i]]
    if robust:
        click.echo("rejected rows: " + (", ".join(f"{i + 1} ({res.labels[i]})" for i in bad)
                                        or "none"))
    if sus:
        click.echo("suspect rows (p below 0.05 or residual above the threshold; kept): "
                   + ", ".join(f"{i + 1} ({res.labels[i]})" for i in sus)
                   + ("" if robust else "; try --robust"))
    if extra is not None:
        click.echo(f"error vs the true camera: reprojection {extra['reprojection_rms_px']:.3f} px "
                   f"rms, {extra['reprojection_max_px']:.3f} px max; localisation "
                   f"{extra['localisation_rms_mm']:.3f} mm rms, "
                   f"{extra['localisation_max_mm']:.3f} mm max (ball over +-120 mm, "
                   f"tilts up to +-10 deg)")


# ---- rig, run, emulate-board, replay, plot ------------------------------------------------
def _mm_pair(text: str, option: str) -> tuple[float, float]:
    """``"X,Y"`` in mm -> (x, y) in m, or a one-line UserError naming the option."""
    import math

    from ballplate import units

    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{option} '{text}': expected two numbers X,Y in mm, e.g. 50,-20") from None
    for v in (x, y):
        if math.isnan(v):
            raise UserError(f"{option} '{text}': {v} is not a number; give X,Y in mm, "
                            "e.g. 50,-20")
        if math.isinf(v):
            raise UserError(f"{option} '{text}': {v} must be finite; give X,Y in mm, "
                            "e.g. 50,-20")
    return units.mm_to_m(x), units.mm_to_m(y)


def _check_duration(value: float, zero_ok: bool) -> None:
    """A UserError naming ``--duration`` unless it is a finite number of seconds (more than
    1 s, or with ``zero_ok`` zero for "until Ctrl-C" or positive)."""
    import math

    if math.isnan(value):
        raise UserError("--duration nan: not a number; give the run length in s")
    if math.isinf(value):
        raise UserError(f"--duration {value:g}: must be finite"
                        + (" (0 runs until Ctrl-C)" if zero_ok else ""))
    if zero_ok and value < 0:
        raise UserError(f"--duration {value:g}: must be zero (until Ctrl-C) or positive")
    if not zero_ok and not value > 1.0:
        raise UserError(f"--duration {value:g}: must be more than 1 s (the final position "
                        "is averaged over the last second)")


@main.group("rig", short_help="Rig files: write a commented template.")
def rig_group() -> None:
    """Rig files: the camera, board, axes, limits and controller of a real rig.

    \b
    Examples:
      ballplate rig init lab.toml          # write a commented template
      ballplate run --rig lab.toml         # run the loop on that rig
    """


@rig_group.command("init", short_help="Write a commented rig-file template.")
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
def rig_init(path: str, force: bool) -> None:
    """Write a commented rig-file template to PATH ("-": to stdout).

    The template runs as it is on the built-in board emulator with a simulated
    camera; edit [camera] source and [board] port for a real rig (docs/rig.md).

    \b
    Examples:
      ballplate rig init lab.toml
      ballplate rig init lab.toml --force
      ballplate rig init - | less
    """
    from pathlib import Path

    from ballplate.rig.rigfile import load_rig, rig_template

    if path == "-":  # standard output, as most tools read "-"
        click.echo(rig_template(), nl=False)
        return
    p = Path(path)
    if p.exists() and not force:
        raise UserError(f"{p}: already exists; use --force to overwrite it")
    try:
        p.write_text(rig_template())
    except OSError as exc:
        raise UserError(f"{p}: cannot write ({exc.strerror})") from None
    load_rig(p)  # the template must load (guards against a broken template)
    click.echo(f"wrote {p}")


def _loop_factory(params, controller_name: str, ball_lost: float, locator=None, gains=None,
                  camera=None, drift=None, rig=None):
    """The controller and a loop factory; ``camera`` the localisation camera (default the
    rig's ``[scene]`` lens, else ``params.camera``), ``drift`` the drift watch's
    configuration, ``rig`` (a RigConfig) gives the detector's ``[detector]`` model, the
    ``[limits]`` not-found time and a ``[scene]``'s lens."""
    from ballplate.control.estimate import BallEstimator, EstimatorConfig
    from ballplate.control.registry import make_controller
    from ballplate.experiments import drift_watch
    from ballplate.loop import Loop, VisionLocator
    from ballplate.vision.camera import Camera

    controller = make_controller(controller_name, params, gains)
    scene = rig.scene.scene() if rig is not None else None
    if locator is None:
        if camera is None:
            camera = scene.camera(params) if scene is not None else Camera.from_params(params)
        detector = rig.detector.make(camera, params) if rig is not None else None
        locator = VisionLocator(camera, params, detector=detector)
    not_found = rig.limits.ball_not_found if rig is not None else 2.0

    def factory(source, actuator, recorder):
        est = BallEstimator(params, EstimatorConfig(coast_time=ball_lost))
        return Loop(source, actuator, controller, locator, params, estimator=est,
                    recorder=recorder, watch=drift_watch(params, drift),
                    not_found_timeout=not_found)

    return controller, factory


def _reference(controller, start, target, trajectory: str, params=None, where: str = "",
               tilt_max: float | None = None):
    """The run's reference; a bad trajectory, or one leaving the plate or the camera's view
    of ``params`` or needing more tilt than ``tilt_max`` (rad) allows
    (``ballplate.experiments.check_trajectory``), is a UserError prefixed with ``where``
    (e.g. the rig file and key it came from)."""
    from ballplate.control.reference import Step, parse_trajectory
    from ballplate.experiments import check_trajectory

    if trajectory:
        try:
            ref = parse_trajectory(trajectory, target)
            if params is not None:
                check_trajectory(ref, params, trajectory, tilt_max)
        except ValueError as exc:
            raise UserError(f"{where}{exc}") from None
        return ref
    return Step(tuple(start), tuple(target), smooth_time=controller.step_smooth_time)


_FAULT_HELP = ("Inject a fault into the simulated rig at T s for D s, e.g. push:vx=200@5, "
               "drop@3+1, latency:ms=150@4+2 (repeatable; kinds and arguments: "
               "docs/faults.md).")


def _faults(cli_specs, rig=None, rig_path: str = "", board: str = "simulated") -> tuple:
    """The faults to inject: the rig file's ``faults``, then ``--fault``; a bad spec or a
    board backend that cannot take one is a one-line UserError (exit 2)."""
    from ballplate.faults import fault_meta, parse_fault, parse_faults

    specs = []
    if rig is not None and rig.faults:
        specs += [(f"{rig_path}: 'faults'", s) for s in parse_faults(rig.faults)]
    specs += [("--fault", parse_fault(t)) for t in cli_specs]
    for where, spec in specs:
        boards = fault_meta(spec.kind)["boards"]
        if board not in boards:
            raise UserError(f"{where} {spec.text()!r}: {spec.kind} is injected on board "
                            f"backend {' or '.join(boards)} only, not {board!r}; leave it out")
    return tuple(sorted((s for _, s in specs), key=lambda s: s.t_s))


def _on_plate(p, params, what: str) -> None:
    """A UserError naming ``what`` unless each coordinate of ``p`` (m) is on the plate."""
    import math

    from ballplate import units

    hw = params.plate.half_width - params.ball.radius
    if not all(math.isfinite(v) and abs(v) <= hw for v in p):
        mm = [round(float(v), 1) for v in units.m_to_mm(list(p))]
        raise UserError(f"{what} {mm} mm is off the plate (each coordinate within "
                        f"+-{units.m_to_mm(hw):.0f} mm)")


def _localisation_camera(rig, params, seed: int):
    """The camera the run localises with: a real camera's stored calibration (the rig
    file's, ``params.camera``); for a simulated camera (it renders ``params.camera``,
    the simulator's truth) a calibration made on the simulator, never the truth."""
    from ballplate.registry import cameras

    if rig.calibration.stored:  # made by `calibrate --rig` (on this camera or simulator)
        return (rig.calibration.camera(params.camera.width, params.camera.height),
                f"the calibration stored in {rig.source}")
    if cameras.metadata(rig.backends()[0]).get("source") is not None:
        return None, "the rig file's calibration"  # a device or a video: params.camera
    from ballplate.experiments import calibrated_camera

    return calibrated_camera(params, seed)


def _check_rig_camera(rig, rig_path: str) -> None:
    """A camera file that is not there, as one line naming the rig file's key (the backends
    and their pairing are checked when the rig file is read)."""
    from ballplate.registry import cameras

    camera, _ = rig.backends()
    src = rig.camera.source
    if cameras.metadata(camera).get("source") == "file" and not (rig.base_dir() / src).exists():
        raise UserError(f"{rig_path}: 'camera.source' = {src!r}: no such video file "
                        f"({rig.base_dir() / src}); give a device index (\"0\"), a video file "
                        "or \"sim\"")


class _Progress:
    """A click progress bar over rig time on a terminal's stderr; nothing for open-ended
    runs or when stderr is not a terminal."""

    def __init__(self, duration: float, show: bool, label: str = "running") -> None:
        import math
        import sys

        self.bar = None
        self.done = 0
        # a bar only on a terminal: elsewhere click prints its label alone, a stray line
        if show and math.isfinite(duration) and duration > 0 and sys.stderr.isatty():
            self.scale = 100.0
            self.bar = click.progressbar(length=int(duration * self.scale), label=label,
                                         file=sys.stderr, show_eta=True)
            self.bar.__enter__()

    def __call__(self, t: float) -> None:
        if self.bar is not None and t == t:
            k = int(t * self.scale)
            if k > self.done:
                self.bar.update(k - self.done)
                self.done = k

    def close(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None


class _LazyProgress:
    """``progress(t, total)``: a :class:`_Progress` made at the first call, when the total
    simulated time is known (``ballplate.experiments`` calls it after every frame)."""

    def __init__(self, show: bool, label: str) -> None:
        self.show, self.label, self.bar = show, label, None

    def __call__(self, t: float, total: float) -> None:
        if self.bar is None:
            self.bar = _Progress(total, self.show, self.label)
        self.bar(t)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None  # closed once: a stopped command closes it before its last line


def _video_hook(recorder, params):
    """Annotated video: full frames, detection (green) and target (red) drawn."""
    import math

    import numpy as np

    from ballplate.vision.camera import Camera
    from ballplate.vision.localize import ball_centre_world

    cam = Camera.from_params(params)

    def hook(frame, row):
        ref = np.array([row.get("x_ref_m", math.nan), row.get("y_ref_m", math.nan)])
        tilt = np.array([row.get("alpha_rad", 0.0), row.get("beta_rad", 0.0)])
        target_uv = None
        if np.all(np.isfinite(ref)) and np.all(np.isfinite(tilt)):
            target_uv = tuple(cam.project(ball_centre_world(params, tilt, ref)))
        det = (row.get("u_px", math.nan), row.get("v_px", math.nan))
        recorder.write_frame(frame.image, origin=frame.origin, detection_uv=det,
                             target_uv=target_uv, size=(cam.width, cam.height),
                             text=f"t = {row.get('t_s', 0.0):.2f} s")

    return hook


@main.command("run", short_help="Run the loop on a rig or the simulator; write a run folder.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig file (TOML); without it the loop runs on the simulator.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Run folder to write (default runs/<timestamp>-<name>/).")
@click.option("--name", default=None, help="Run name in the folder name (default: rig name).")
@click.option("--controller", type=CONTROLLER, default=None,
              help="A registered controller (overrides the rig file's controller.name).")
@click.option("--target", default=None, help="Target X,Y in mm (overrides the rig file).")
@click.option("--start", default=None,
              help="Simulated ball start X,Y in mm (not with a serial board: a real ball "
                   "is placed by hand).")
@click.option("--trajectory", default=None, help="circle:R,T | figure8:R,T | square:R,T (mm, s).")
@click.option("--duration", type=float, default=None,
              help="Run length in s; 0 runs until Ctrl-C (default: rig file, else 10).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the simulation.")
@click.option("--video", is_flag=True, help="Also write an annotated video.avi.")
@click.option("--fault", "fault_specs", multiple=True, metavar="KIND[:K=V,...]@T[+D]",
              help=_FAULT_HELP + " Simulated board backend only.")
@click.option("--auto-correct/--no-auto-correct", default=True, show_default=True,
              help="When the drift watch sees the camera moved: re-estimate its pose from the "
                   "plate markers and go on, or only raise the alarm (beyond its limit the "
                   "plate is levelled and the run stops, exit 1, either way).")
@click.option("--quiet", is_flag=True, help="No progress bar, no warnings.")
def run_cmd(rig_path, out_dir, name, controller, target, start, trajectory, duration, seed,
            video, fault_specs, auto_correct, quiet) -> None:
    """Run the closed loop on a rig (or the simulator) and write a run folder.

    The folder holds config.toml (resolved configuration), log.csv (one row per
    frame, written as the run goes), summary.json (status, latency, jitter,
    dropped frames, board link) and path/xy/tilt plots.  Ctrl-C or SIGTERM
    levels the plate, flushes the log, closes the devices and exits 0; a
    device failure levels the plate if it can and exits 1 with one line, as
    do a file that cannot be written (disk full, read-only: the file and the
    reason named) and a run that ends with the ball never seen, lost or off the plate (the
    reason is in summary.json).  A target, start or trajectory outside the
    camera's view or beyond the tilt limit is refused before the run (exit 2).

    \b
    Examples:
      ballplate run                                  # simulator, (0,0) -> (50,50) mm
      ballplate run --target 40,-20 --controller pid
      ballplate rig init lab.toml && ballplate run --rig lab.toml --out runs/lab1
      ballplate run --rig lab.toml --trajectory circle:50,8 --duration 20 --video
      ballplate run --fault push:vx=300@4 --fault drop@7+1   # watch it recover
    """
    import math
    import sys

    from ballplate import units
    from ballplate.experiments import check_in_view, run_failure
    from ballplate.interfaces import CAP_STATUS, capabilities
    from ballplate.registry import boards
    from ballplate.rig.record import RunRecorder
    from ballplate.rig.rigfile import RigConfig, load_rig
    from ballplate.rig.session import open_rig, open_simulator, run_session

    rig = load_rig(rig_path) if rig_path else RigConfig()
    c = rig.controller
    ctrl_name = controller or c.name
    tgt = _mm_pair(target, "--target") if target is not None else c.target
    st = _mm_pair(start, "--start") if start is not None else c.start
    traj = trajectory if trajectory is not None else c.trajectory
    if duration is not None:
        _check_duration(duration, zero_ok=True)
    dur = c.duration if duration is None else duration
    dur = math.inf if dur == 0 else dur
    params = rig.params()
    key = f"{rig_path}: 'controller." if rig_path else "'controller."
    tgt_what = "--target" if target is not None else f"{key}target_mm' ="
    st_what = "--start" if start is not None else f"{key}start_mm' ="
    _on_plate(tgt, params, tgt_what)
    _on_plate(st, params, st_what)
    board = rig.backends()[1] if rig_path else "simulated"
    if start is not None and boards.metadata(board).get("port") == "device":
        raise UserError(f"--start: {rig_path} drives a real rig (board backend {board!r}), "
                        "where the ball cannot be placed from here; put it on the plate by "
                        "hand and leave --start out")
    fault_list = _faults(fault_specs, rig, rig_path, board)
    tilt_max = min(rig.limits.tilt_max, params.limits.tilt_command_max)
    check_in_view(tgt, params, tgt_what, tilt_max)
    check_in_view(st, params, st_what, tilt_max)
    if rig_path:
        _check_rig_camera(rig, rig_path)
    loc_camera, camera_source = _localisation_camera(rig, params, seed)
    from ballplate.vision.drift import DriftConfig

    ctl, factory = _loop_factory(params, ctrl_name, rig.limits.ball_lost, gains=c.gains,
                                 camera=loc_camera, drift=DriftConfig(auto_correct=auto_correct),
                                 rig=rig)
    reference = _reference(ctl, st, tgt, traj, params,
                           "" if trajectory is not None else f"{key}trajectory': ", tilt_max)
    run_name = name or (rig.name if rig_path else "sim")
    config = {
        "rig": rig.to_dict() if rig_path else {"kind": "simulator"},
        "run": {"controller": ctrl_name, "target_m": list(tgt), "start_m": list(st),
                "trajectory": traj, "duration_s": dur if math.isfinite(dur) else 0.0,
                "seed": seed, "faults": [f.text() for f in fault_list]},
        "params": params.to_dict(),
        **_truth_config(rig.true_params(params) if rig.has_truth else None),
    }
    recorder = RunRecorder(out_dir, name=run_name, config=config, video=video,
                           fps=params.camera.fps)
    try:
        if rig_path:  # the start is where a simulated ball starts (ignored by a real rig)
            opened = open_rig(_with_start(rig, st), seed=seed, params=params)
        else:
            opened = open_simulator(params, seed=seed, ball_pos=st)
    except Exception as exc:  # the run folder still says what happened
        recorder.close({"status": "error", "message": str(exc), "exit_code": 1})
        raise
    extra = {"controller": ctrl_name, "camera": camera_source,
             "target_mm": list(units.m_to_mm(tgt))}
    if fault_list:  # a simulated rig or the emulator (checked above); records fill in
        from ballplate.rig.faults import inject

        try:
            extra["faults"] = inject(opened, fault_list, seed=seed).records
        except BaseException:
            opened.close()
            recorder.close({"status": "error", "message": "faults not injected", "exit_code": 2})
            raise
    warn = None if quiet else (lambda m: click.echo(f"ballplate: warning: {m}", err=True))
    progress = _Progress(dur, show=not quiet)
    try:
        result = run_session(opened, factory, reference, dur, recorder,
                             frame_hook=_video_hook(recorder, params) if video else None,
                             timeout=rig.camera.timeout, budget=rig.limits.budget
                             * params.camera.period, warn=warn, stop_signals=True,
                             progress=progress, extra_summary=extra)
    finally:
        progress.close()
    t = result.meta.get("timing", {})
    med = t.get("latency_median_s")
    message = result.message + _warn_plots(recorder)
    if recorder.write_errors and result.meta["exit_code"] == 0:  # the summary: disk full
        result.meta["exit_code"], message = 1, recorder.write_errors[0]
    if result.meta["exit_code"] == 0 and result.status != "stopped":  # Ctrl-C stays exit 0
        src = opened.source
        reason = run_failure(result, src.status if CAP_STATUS in capabilities(src) else "ok")
        if reason is not None:  # the run did not reach its goal: exit 1, said in the summary
            _amend_summary(recorder.path, {"exit_code": 1, "reason": reason})
            result.meta["exit_code"], message = 1, reason
    line = (f"{message}: {t.get('frames', 0)} frames, "
            f"{t.get('dropped_frames', 0)} dropped"
            + (f", latency median {units.s_to_ms(med):.1f} ms" if med is not None else "")
            + f"; run folder {recorder.path}")
    if result.meta["exit_code"]:
        click.echo(f"ballplate: failed: {line}", err=True)
        sys.exit(result.meta["exit_code"])
    click.echo(line)


def _amend_summary(folder, updates: dict) -> None:
    """Merge ``updates`` into a closed run folder's summary.json."""
    import json
    from pathlib import Path

    from ballplate.rig.record import json_safe

    f = Path(folder) / "summary.json"
    summary = json.loads(f.read_text()) if f.exists() else {}
    summary.update(updates)
    f.write_text(json.dumps(json_safe(summary), indent=2, sort_keys=True, allow_nan=False) + "\n")


def _with_start(rig, start):
    from dataclasses import replace

    return replace(rig, controller=replace(rig.controller, start=tuple(start)))


_SIM_RIG_HELP = ("Rig file whose model the run believes ([model], controller.params, "
                 "[camera]) and whose [sim.truth], if any, is the simulated plant it runs on.")


def _sim_models(rig_path):
    """``--rig`` of the simulator commands: (belief, truth or None, config.toml entries)."""
    from ballplate.model.params import RigParams
    from ballplate.rig.rigfile import load_rig

    if not rig_path:
        return RigParams(), None, {}
    rig = load_rig(rig_path)
    belief = rig.params()
    truth = rig.true_params(belief) if rig.has_truth else None
    return belief, truth, {"rig": rig.to_dict(), **_truth_config(truth)}


def _truth_config(truth) -> dict:
    """The run's config.toml entry for the true plant (none when it is the belief)."""
    return {} if truth is None else {"true_params": truth.to_dict()}


@main.command("emulate-board", short_help="Motor-board emulator on a pty (protocol 1.1).")
@click.option("--speed", type=float, default=1.0, show_default=True,
              help="Clock factor: 1 is real time, 2 twice as fast.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the plant.")
@click.option("--ball", default="0,0", show_default=True, help="Initial ball X,Y in mm.")
@click.option("--params", "params_path", type=click.Path(dir_okay=False),
              help="RigParams TOML of the simulated rig (default: the paper's rig).")
@click.option("--duration", type=float, default=0.0, show_default=True,
              help="Stop after this many board seconds (0: until Ctrl-C).")
def emulate_board_cmd(speed, seed, ball, params_path, duration) -> None:
    """Serve the motor-board protocol on a pseudo-terminal, with the simulated plant behind it.

    Prints the device to connect to; point [board] port of a rig file at it,
    or open it with pyserial.  The board runs the inner plate-angle PID at
    rates.inner_hz and its watchdog levels the plate when the host goes
    silent.  Ctrl-C or SIGTERM stops it (exit 0).

    \b
    Examples:
      ballplate emulate-board                 # prints e.g. /dev/pts/5
      ballplate emulate-board --speed 2 --ball 30,-10
    """
    import signal
    import time

    from ballplate.model.params import RigParams
    from ballplate.rig.emulator import BoardEmulator

    if not 0 < speed < float("inf"):
        raise UserError(f"--speed {speed:g}: must be positive")
    if not duration >= 0:
        raise UserError(f"--duration {duration:g}: must be zero (until Ctrl-C) or positive")
    params = RigParams.load_toml(params_path) if params_path else RigParams()
    ball_pos = _mm_pair(ball, "--ball")
    _on_plate(ball_pos, params, "--ball")
    em = BoardEmulator(params, clock="realtime", speed=speed, seed=seed,
                       ball_pos=ball_pos).start()
    stop = {}

    def on_signal(signum, _frame):
        stop["by"] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    click.echo(f"{em.port}", nl=True)
    click.echo(f"board emulator on {em.port} (protocol 1.1, clock x{speed:g}); "
               "Ctrl-C to stop", err=True)
    try:
        while "by" not in stop and em.exception is None:
            if duration > 0 and em.t >= duration:
                break
            time.sleep(0.05)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        core = em.core
        em.close()
    if em.exception is not None:
        raise RuntimeFailure(f"board emulator crashed: {em.exception}")
    click.echo(f"board emulator stopped at t = {core.t:.2f} s: {core.rx_frames} frames received, "
               f"{core.watchdog_trips} watchdog trips", err=True)


@main.command("replay", short_help="Detect and locate the ball in a recorded video; same log.")
@click.argument("video", type=click.Path(dir_okay=False))
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), required=True,
              help="Rig file: camera calibration, latency, controller.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Run folder to write.")
@click.option("--tilt-log", type=click.Path(dir_okay=False),
              help="log.csv of the recorded run: plate tilt at each frame's capture, from its "
                   "t_s, t_capture_s, alpha_rad, beta_rad columns (default: level).")
@click.option("--quiet", is_flag=True, help="No progress bar, no warnings.")
def replay_cmd(video, rig_path, out_dir, tilt_log, quiet) -> None:
    """Run detection and localisation on a recorded video and write the same log as a run.

    The controller runs too (its commands are logged, not sent anywhere).
    Tilts come from --tilt-log or are taken as level.  Row k of the log is
    frame k of the video; a frame shows the plate at its capture
    (t_capture_s), while the log's encoder tilt (alpha_rad, beta_rad) was read
    at delivery (t_s, one camera latency later).  Replay uses for each frame
    the encoder tilt interpolated in t_s at that frame's t_capture_s.  A log
    without t_s, t_capture_s, alpha_rad and beta_rad is refused.

    \b
    Examples:
      ballplate replay runs/lab1/video.avi --rig lab.toml
      ballplate replay plate.mp4 --rig lab.toml --tilt-log runs/lab1/log.csv --out runs/replay1
    """
    import math
    import sys
    from pathlib import Path

    from ballplate.errors import CameraError
    from ballplate.results import RunResult
    from ballplate.rig.record import RunRecorder
    from ballplate.rig.replay import TiltLog
    from ballplate.rig.rigfile import load_rig
    from ballplate.rig.session import open_replay, run_session

    if not Path(video).exists():
        raise UserError(f"{video}: no such video file")
    rig = load_rig(rig_path)
    params = rig.params()
    tilts = None
    if tilt_log:
        tilts = TiltLog.from_log(RunResult.from_run_dir(tilt_log, "loop"), str(tilt_log))
    try:  # camera backend "video" (unpaced), board backend "replay"
        opened = open_replay(rig, video, params, tilts)
    except CameraError:  # the file is there (checked above) but OpenCV cannot decode it
        raise UserError(f"{video}: cannot open as a video (OpenCV cannot decode it)") from None
    params, cam = opened.params, opened.source
    ctl, factory = _loop_factory(params, rig.controller.name, rig.limits.ball_lost,
                                 gains=rig.controller.gains, rig=rig)
    reference = _reference(ctl, rig.controller.start, rig.controller.target,
                           rig.controller.trajectory, params,
                           f"{rig_path}: 'controller.trajectory': ")
    recorder = RunRecorder(out_dir, name=f"replay-{Path(video).stem}",
                           config={"replay": {"video": str(video), "rig": rig.to_dict()}})
    n_frames = cam.frame_count
    if tilts is not None and n_frames and len(tilts) != n_frames and not quiet:
        click.echo(f"ballplate: warning: {tilt_log} has {len(tilts)} rows, {video} "
                   f"{n_frames} frames; tilts are taken by row"
                   + (", the last one held" if len(tilts) < n_frames else ""), err=True)
    progress = _Progress(n_frames / cam.fps if n_frames else math.inf, show=not quiet,
                         label="replay")
    try:
        result = run_session(opened, factory, reference, math.inf, recorder,
                             timeout=rig.camera.timeout, progress=progress,
                             warn=None if quiet else
                             (lambda m: click.echo(f"ballplate: warning: {m}", err=True)))
    finally:
        progress.close()
    frames = result.meta.get("timing", {}).get("frames", 0)
    if result.meta["exit_code"]:
        click.echo(f"ballplate: failed: {result.message}; run folder {recorder.path}", err=True)
        sys.exit(result.meta["exit_code"])
    click.echo(f"replayed {frames} frames; run folder {recorder.path}")


@main.command("plot", short_help="Redraw a run folder's plots.")
@click.argument("run_dir", type=click.Path(file_okay=False))
def plot_cmd(run_dir) -> None:
    """Redraw a run folder's plots (path.png, xy_t.png, tilt_t.png) from its log.csv.

    \b
    Examples:
      ballplate plot runs/20260101-120000-sim
      ballplate plot runs/20260101-120000-table2   # each of run1/, run2/, run3/
    """
    from pathlib import Path

    from ballplate.plots import plot_run

    # a folder of several runs (experiment table2 --out DIR: run1/, run2/, ...) plots each
    subruns = sorted(p.parent for p in Path(run_dir).glob("*/log.csv"))
    folders = subruns if subruns and not (Path(run_dir) / "log.csv").exists() else [run_dir]
    for folder in folders:
        try:
            files = plot_run(folder)  # a folder without a log: a one-line RecordError
        except OSError as exc:  # the log was read (RecordError otherwise): a plot not written
            raise UserError(f"{folder}: cannot be written ({exc.strerror or exc}: "
                            f"{Path(exc.filename or folder).name}); copy the run folder "
                            "somewhere writable or make it writable") from None
        if not files:
            raise UserError(f"{folder}: the log has no rows to plot")
        click.echo("wrote " + ", ".join(str(f) for f in files))


# ---- dashboard ---------------------------------------------------------------------------
@main.command("dashboard", short_help="A live dashboard in the browser: watch, steer, tune.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig file (TOML); without it the simulator runs.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to serve on; any other than this machine's needs the access token.")
@click.option("--port", type=click.IntRange(1, 65535), default=8050, show_default=True)
@click.option("--controller", type=CONTROLLER, default=None,
              help="A registered controller (overrides the rig file's controller.name).")
@click.option("--speed", type=float, default=1.0, show_default=True,
              help="Simulator: simulated seconds per wall second.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the simulation.")
@click.option("--out", "out_root", type=click.Path(file_okay=False), default="runs",
              show_default=True, help="Where the record toggle writes run folders.")
@click.option("--token", default=None,
              help="Access token to require (default: a new one when --host is not local).")
def dashboard_cmd(rig_path, host, port, controller, speed, seed, out_root, token) -> None:
    """Serve a live dashboard: the camera view with the detection, estimate and target drawn,
    live plots, click on the plate to send the ball there, trajectories, controller and gain
    changes while running, level / stop / start and a record toggle (docs/dashboard.md).

    \b
    Examples:
      ballplate dashboard                       # simulator on http://127.0.0.1:8050/
      ballplate dashboard --rig lab.toml --host 0.0.0.0   # prints the URL with its token
    """
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        raise UserError("the dashboard needs its extra: "
                        "pip install 'ballplate[dashboard]'") from None
    from ballplate.dashboard.app import serve
    from ballplate.dashboard.engine import LiveLoop
    from ballplate.rig.rigfile import RigConfig, load_rig
    from ballplate.rig.session import open_rig, open_simulator

    rig = load_rig(rig_path) if rig_path else RigConfig()
    params = rig.params()
    if rig_path:
        _check_rig_camera(rig, rig_path)
        opened = open_rig(rig, seed=seed, params=params)
    else:
        opened = open_simulator(params, seed=seed, ball_pos=rig.controller.start)
    try:
        live = LiveLoop(opened, controller or rig.controller.name, rig.controller.gains,
                        speed=speed, ball_lost=rig.limits.ball_lost, out_root=out_root,
                        config={"rig": rig.to_dict() if rig_path else {"kind": "simulator"}})
    except BaseException:
        opened.close()
        raise
    serve(live, host, port, token, echo=click.echo)


# ---- experiment, simulate, demo -----------------------------------------------
def _ignore_sigint() -> None:
    """Ignore further Ctrl-C while a stopped command writes what it completed."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _write_json(path, obj: dict) -> None:
    """Write ``obj`` as strict JSON to ``path`` (a file that cannot be written: exit 1)."""
    import json

    from ballplate.rig.record import json_safe

    try:
        path.write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")
    except OSError as exc:
        raise RuntimeFailure(f"{path}: cannot write ({exc.strerror or exc})") from None


def _warn_plots(recorder) -> str:
    """Warn about the plots a closed run folder is missing; return a note for the last line."""
    missing = getattr(recorder, "plots_missing", [])
    if not missing:
        return ""
    names = ", ".join(str(recorder.path / n) for n in missing)
    click.echo(f"ballplate: warning: plots not written: {names}", err=True)
    return f", plots missing ({', '.join(missing)})"


def _out_folder(out_dir: str | None, name: str):
    """The run folder to write: --out DIR, or runs/<timestamp>-<name>."""
    from pathlib import Path

    from ballplate.rig.record import run_dir_name

    p = Path(out_dir) if out_dir else Path("runs") / run_dir_name(name)
    if out_dir is None:  # two runs started in the same second: -2, -3, ... as RunRecorder
        base, k = p, 2
        while p.exists():
            p, k = base.with_name(f"{base.name}-{k}"), k + 1
    if (p / "summary.json").exists():
        raise UserError(f"{p}: already holds a run (summary.json); choose another --out")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{p}: cannot create the folder ({exc.strerror})") from None
    return p


# ---- identify ----------------------------------------------------------------------------
@main.command("identify", short_help="Identify the rig: latency, motors, ball, level offset.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help="Rig file (default: the built-in simulator with a hidden truth).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Run folder (default runs/<time>-identify).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout (SI).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of a simulated rig.")
@click.option("--write", is_flag=True,
              help="Adopt the result: write it as the [model] table of the --rig file.")
@click.argument("run_dir", required=False, type=click.Path(), default=None)
def identify_cmd(rig_path, out_dir, as_json, seed, write, run_dir) -> None:
    """Run an identification experiment on the rig and fit what it is (docs/identify.md).

    Inner-loop steps and a chirp per axis (motor time constant and gain, dead zone,
    backlash), the camera latency and its jitter from the plate's markers against the
    encoders, and roll tests under closed-loop supervision (ball inertia ratio, level
    offset, rolling resistance).  Writes identify.json, model.toml (a [model] section
    to adopt into the rig file) and fit plots to the run folder.  A ball lost or off
    the plate stops it: exit 1, the reason in summary.json.

    \b
    Examples:
      ballplate identify                  # the simulator, with a hidden truth
      ballplate identify --rig lab.toml --out runs/ident1 --json
      ballplate identify --rig lab.toml --write   # then: ballplate tune --rig lab.toml
      ballplate identify runs/circle --json # what an existing run's log allows

    With RUN_DIR (a run folder of simulate, experiment or run), no experiment is run:
    the ball's moves in its log are fitted (latency, inertia ratio, level offset,
    rolling resistance when the ball went both ways; docs/identify.md).
    """
    import json

    from ballplate.identify import IdentifyFailure, identify, open_for_identify, write_model_toml
    from ballplate.plots import plot_identification

    if write and not rig_path:
        raise click.UsageError("--write needs --rig: the rig file to write [model] into")
    if run_dir is not None:  # fit an existing run's log; --rig only says where to --write
        from types import SimpleNamespace

        from ballplate.identify_log import fit_run_log

        ident = fit_run_log(run_dir)
        opened = SimpleNamespace(what=f"the log of {run_dir}", belief=ident.belief)
        folder = _out_folder(out_dir, "identify")
    else:
        folder = _out_folder(out_dir, "identify")
        opened = open_for_identify(rig_path, seed=seed)
        try:
            ident = identify(opened.source, opened.actuator, opened.belief, clock=opened.clock,
                             inner_design=opened.inner_design)
        except IdentifyFailure as exc:
            _write_json(folder / "summary.json", {"status": "failed", "reason": str(exc),
                                                  "exit_code": 1, "rig": opened.what})
            raise RuntimeFailure(str(exc)) from None
        finally:
            opened.close()
    _write_json(folder / "identify.json", ident.to_json())
    write_model_toml(folder / "model.toml", ident)
    if run_dir is None:
        plot_identification(ident, folder)
    _write_json(folder / "summary.json", {"status": "ok", "exit_code": 0, "rig": opened.what,
                                          "not_fitted": ident.not_fitted})
    if write:
        from ballplate.rig.rigfile import save_model

        save_model(rig_path, ident.model_values())
    if as_json:
        click.echo(json.dumps(ident.to_json(), indent=2))
        return
    bel = opened.belief.to_dict()

    def g4(v):  # four significant digits, nested lists kept
        return [g4(x) for x in v] if isinstance(v, list | tuple) else float(f"{v:.4g}")

    click.echo(f"identified {opened.what} (SI units, 95 % intervals):")
    for key, e in ident.to_json().items():
        node = bel
        for part in key.split("."):
            node = node.get(part, {}) if isinstance(node, dict) else {}
        was = "" if node == {} else f"   (rig file: {g4(node)})"
        click.echo(f"  {key:34s} {g4(e['value'])}  ci95 {g4(e['ci95'])}{was}")
    for key, why in ident.not_fitted.items():
        click.echo(f"  {key:34s} {why}")
    if write:
        click.echo(f"run folder {folder}; adopted: [model] written into {rig_path}")
    else:
        click.echo(f"run folder {folder}; to adopt, copy the [model] table of "
                   f"{folder / 'model.toml'} into the rig file (or run again with --write)")


@main.group("experiment", short_help="The paper's experiments (Table 2), camera in the loop.")
def experiment_group() -> None:
    """The paper's experiments, camera in the loop on the simulated rig.

    \b
    Examples:
      ballplate experiment table2                   # default controller
      ballplate experiment table2 --controller pid  # the paper's cascade PID
    """


@experiment_group.command("table2")
@click.option("--controller", type=CONTROLLER, default="default", show_default=True,
              help="A registered controller (pid, lqr, mpc, ...); default: lqr.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Folder for the runs, summary.json and fig6.png "
                   "(default runs/<timestamp>-table2-<controller>).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the rig, camera noise and calibration.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help=_SIM_RIG_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def experiment_table2(controller, as_json, out_dir, seed, rig_path, quiet) -> None:
    """Table 2: (0,0) -> (50,50), (40,-20), (-20,30) mm, beside the paper's numbers.

    Runs each positioning experiment on RigParams() (with its imperfections),
    rendered frames, detection and localisation with the camera matrix from the
    calibration made on the simulated rig (3 x 3 tilts); prints target, reached position, X and Y
    error, settling time (2 mm band) and overshoot, and writes a figure like
    the paper's Fig. 6.  Ctrl-C stops as `run` does (exit 0): the rows completed
    and their figure are kept, summary.json says "stopped" and how many completed.

    \b
    Examples:
      ballplate experiment table2
      ballplate experiment table2 --controller pid --json
      ballplate experiment table2 --out runs/t2
      ballplate experiment table2 --rig lab.toml   # its [model] on its [sim.truth]
    """
    import json
    import sys

    from ballplate.control.registry import resolve_name
    from ballplate.experiments import STOPPED_SUMMARY, table2
    from ballplate.rig.record import json_safe

    name = controller
    params, truth, rig_config = _sim_models(rig_path)
    folder = _out_folder(out_dir, f"table2-{name}")
    progress = _LazyProgress(not quiet, f"table2 {resolve_name(name)}")
    try:
        res = table2(name, seed=seed, params=params, truth=truth, out_dir=folder,
                     progress=progress, config={"params": params.to_dict(), **rig_config}
                     if rig_config else None)
    except KeyboardInterrupt as exc:  # Ctrl-C, as `run`: the rows completed kept, exit 0
        _ignore_sigint()
        progress.close()
        part = getattr(exc, "partial", None)
        rows = part.rows if part is not None else []
        _write_json(folder / "summary.json", {
            **STOPPED_SUMMARY, "controller": resolve_name(name), "rows": rows,
            "completed": len(rows), "figure": "fig6.png" if rows else None})
        click.echo(f"stopped by SIGINT: {len(rows)} of 3 runs completed; run folder {folder}")
        sys.exit(0)
    finally:
        progress.close()
    summary = json_safe(res.to_json())
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if as_json:
        click.echo(json.dumps(json_safe(res.to_json()), allow_nan=False))
    else:
        click.echo(res.text())
        click.echo(f"wrote {folder}/ (summary.json, fig6.png, run1..run3)")


@experiment_group.command("compare")
@click.option("--controllers", default="pid,lqr,mpc", show_default=True,
              help="Registered controllers to compare, comma-separated.")
@click.option("--seeds", default="0", show_default=True,
              help="Seeds, comma-separated (every controller runs every seed).")
@click.option("--fast", is_flag=True, help="The fast path (no rendering) instead of the camera.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Folder for the runs, summary.json and compare.png "
                   "(default runs/<timestamp>-compare).")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help=_SIM_RIG_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def experiment_compare(controllers, seeds, fast, as_json, out_dir, rig_path, quiet) -> None:
    """PID, LQR and MPC on the same rig, seeds and moves, in one table.

    Every controller runs Table 2 and a circle (50 mm, 8 s), a figure-8 and a
    square (40 mm, 8 s), camera in the loop, with the same seeds; the table
    gives medians over the seeds of the worst Table 2 error, settling and
    overshoot and the time-aligned tracking RMS, max and lag.  A run in which
    the ball is lost or leaves the plate is listed and the command exits 1.

    \b
    Examples:
      ballplate experiment compare
      ballplate experiment compare --controllers lqr,mpc --seeds 0,1,2 --json
    """
    import json
    import sys

    from ballplate.experiments import compare
    from ballplate.rig.record import json_safe

    names = [c.strip() for c in controllers.split(",") if c.strip()]
    if not names:
        raise UserError("--controllers: give at least one registered controller name")
    for n in names:
        CONTROLLER.convert(n, None, None)  # unknown names: exit 2, listing the known ones
    try:
        seed_list = [int(x) for x in seeds.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--seeds: '{seeds}' is not a comma-separated list of whole "
                        "numbers, e.g. 0,1,2") from None
    if not seed_list or min(seed_list) < 0:
        raise UserError(f"--seeds: '{seeds}': give one or more seeds >= 0, e.g. 0,1,2")
    params, truth, rig_config = _sim_models(rig_path)
    folder = _out_folder(out_dir, "compare")
    bar = _LazyProgress(not quiet, "compare")
    try:
        res = compare(names, seed_list, params=params, truth=truth, vision=not fast,
                      out_dir=folder, progress=lambda done, total: bar(done, total))
    except KeyboardInterrupt:
        _ignore_sigint()
        bar.close()
        click.echo(f"stopped by SIGINT; the runs so far are in {folder}")
        sys.exit(0)
    finally:
        bar.close()
    out = json_safe(res.to_json())
    code = 1 if res.failures else 0
    _write_json(folder / "summary.json", {**out, "exit_code": code, **(
        {"params": params.to_dict(), **rig_config} if rig_config else {})})
    if as_json:
        click.echo(json.dumps(out, allow_nan=False))
    else:
        click.echo(res.text())
        click.echo(f"wrote {folder}/ (summary.json, compare.png, one folder per run)")
    if res.failures:
        for line in res.failures:
            click.echo(f"ballplate: failed: {line}", err=True)
        sys.exit(1)


@main.command("simulate",
              short_help="One closed-loop run on the simulated rig, camera in the loop.")
@click.option("--start", default="0,0", show_default=True, help="Ball start X,Y in mm.")
@click.option("--target", required=True, help="Target X,Y in mm (trajectory centre).")
@click.option("--duration", type=float, default=None,
              help="Run length, s (default 8 for a step, two periods + 1 for a trajectory).")
@click.option("--controller", type=CONTROLLER, default="default", show_default=True,
              help="A registered controller (pid, lqr, mpc, ...); default: lqr.")
@click.option("--trajectory", default=None,
              help="circle:R,T | figure8:R,T | square:R,T (R in mm, T in s), centred on "
                   "--target.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the run.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Run folder: log.csv, summary.json, PNG plots "
                   "(default runs/<timestamp>-simulate).")
@click.option("--fault", "fault_specs", multiple=True, metavar="KIND[:K=V,...]@T[+D]",
              help=_FAULT_HELP)
@click.option("--auto-correct/--no-auto-correct", default=True, show_default=True,
              help="When the drift watch sees the camera moved: re-estimate its pose from the "
                   "plate markers and go on, or only raise the alarm (beyond its limit the "
                   "plate is levelled and the run stops, exit 1, either way).")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None,
              help=_SIM_RIG_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def simulate_cmd(start, target, duration, controller, trajectory, seed, as_json, out_dir,
                 fault_specs, auto_correct, rig_path, quiet) -> None:
    """One closed-loop run on the simulated rig, camera in the loop.

    Prints (or with --json, one JSON object on stdout) the final position (true,
    averaged over the last second), the vision's, the error per axis, settling
    time (2 mm band) and overshoot, or the tracking RMS after the first period
    for a --trajectory (centred on --target; the ball starts at --start).  The
    run folder holds config.toml, log.csv, summary.json and the plots.  A run
    that ends with the ball never seen, lost or off the plate exits 1 (the
    reason on stderr and in summary.json); points or a trajectory outside the
    camera's view or beyond the tilt limit are refused before the run (exit 2).
    Ctrl-C stops the run as for `run`: the log so far is kept, summary.json says
    "stopped", one line names the folder, exit 0.  A file that cannot be
    written (disk full...) ends the run with one line naming it, exit 1.

    \b
    Examples:
      ballplate simulate --target 50,50
      ballplate simulate --start 20,-10 --target -30,40 --controller pid --json
      ballplate simulate --target 0,0 --trajectory circle:50,8 --out runs/circle
      ballplate simulate --target 50,50 --fault push:vx=300@2 --fault occlusion@5+1
      ballplate simulate --target 50,50 --rig lab.toml   # its [model] on its [sim.truth]
    """
    import json
    import sys

    from ballplate.control.registry import resolve_name
    from ballplate.errors import RecordWriteError
    from ballplate.experiments import (
        check_in_view,
        close_recorder,
        closed_on_error,
        make_recorder,
        plan_run,
        run_failure,
        simulate,
    )
    from ballplate.rig.record import json_safe

    name = controller
    if duration is not None:
        _check_duration(duration, zero_ok=False)
    st = _mm_pair(start, "--start")
    tg = _mm_pair(target, "--target")
    # bad input (off the plate or the camera's view, a trajectory beyond the tilt limit):
    # one line, no folder left behind
    params, truth, rig_config = _sim_models(rig_path)
    for p, what in ((st, "--start"), (tg, "--target")):
        _on_plate(p, params, what)
    for p, what in ((st, "--start"), (tg, "--target")):
        check_in_view(p, params, what)
    plan = plan_run(st, tg, duration, name, trajectory, params, smooth_time=0.0)
    fault_list = _faults(fault_specs)
    folder = _out_folder(out_dir, "simulate")
    recorder = make_recorder(folder, name="simulate", config={
        "run": {"command": "simulate", "controller": plan.controller, "start_m": list(st),
                "target_m": list(tg), "trajectory": trajectory, "duration_s": plan.duration,
                "seed": seed, "faults": [f.text() for f in fault_list]},
        "params": params.to_dict(), **rig_config})
    progress = _LazyProgress(not quiet, f"simulate {resolve_name(name)}")
    try:
        with closed_on_error(recorder):
            from ballplate.vision.drift import DriftConfig

            run = simulate(st, tg, duration=duration, controller=name, trajectory=trajectory,
                           seed=seed, params=params, truth=truth, recorder=recorder,
                           progress=progress, faults=fault_list,
                           drift=DriftConfig(auto_correct=auto_correct))
    except KeyboardInterrupt:  # Ctrl-C, as `run`: the log so far kept, exit 0
        _ignore_sigint()
        progress.close()
        click.echo(f"stopped by SIGINT: {recorder.rows} frames logged; run folder {folder}")
        sys.exit(0)
    except RecordWriteError as exc:  # disk full, read-only...: the file named, exit 1
        progress.close()
        click.echo(f"ballplate: failed: {exc}; run folder {folder}", err=True)
        sys.exit(1)
    finally:
        progress.close()
    out = {"controller": run.controller, "rows": [run.row]}
    if fault_list:
        out["faults"] = run.faults
    reason = run_failure(run.result, run.plant_status)
    close_recorder(recorder, {**out, "status": run.result.status,
                              "plant_status": run.plant_status, "camera": run.camera_source,
                              "exit_code": 0 if reason is None else 1,
                              **({} if reason is None else {"reason": reason})})
    _warn_plots(recorder)
    if as_json:
        click.echo(json.dumps(json_safe(out), allow_nan=False))
    else:
        _print_simulation(run, trajectory, folder)
    if reason is not None:  # the run did not reach its goal: exit 1, said in the summary
        click.echo(f"ballplate: failed: {reason}; run folder {folder}", err=True)
        sys.exit(1)


def _print_simulation(run, trajectory, folder) -> None:
    """The report of ``simulate`` (without --json)."""
    r = run.row

    def xy(v) -> str:
        return f"({v[0]:.2f}, {v[1]:.2f})"

    click.echo(f"controller {run.controller}: start {xy(r['start_mm'])} mm, target "
               f"{xy(r['target_mm'])} mm" + (f", trajectory {trajectory}" if trajectory else ""))
    click.echo(f"  final (true, last 1 s)   {xy(r['final_mm'])} mm")
    click.echo(f"  measured (vision)        {xy(r['measured_mm'])} mm")
    if not trajectory:
        click.echo(f"  error |final - target|   {xy(r['error_mm'])} mm")
    if trajectory:
        rms = r["tracking_rms_mm"]
        click.echo("  tracking RMS (after T)   " + (f"{rms:.2f} mm" if rms is not None else
                   "n/a (nothing after the first period: run longer, --duration)"))
        if rms is not None:
            from ballplate import units

            lag_ms = units.s_to_ms(r["tracking_lag_s"])
            click.echo(f"  tracking max, lag        {r['tracking_max_mm']:.2f} mm, "
                       f"{lag_ms:.0f} ms (ball and reference at capture)")
    else:
        st_s = r["settling_time_s"]
        click.echo(f"  settling (2 mm)          {'never' if st_s is None else f'{st_s:.2f} s'}")
        click.echo(f"  overshoot                {r['overshoot_pct']:.2f} %")
    if run.plant_status != "ok":
        click.echo(f"  run ended early: {run.plant_status}")
    click.echo(f"wrote {folder}/ (log.csv, summary.json, plots)")


@main.command("demo", short_help="Table 2 for the paper's PID and the default controller.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Folder for the figures and summary (default runs/<timestamp>-demo).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def demo_cmd(out_dir, quiet) -> None:
    """Table 2 for the paper's PID and the default controller, side by side (< 1 min).

    Ctrl-C stops as `run` does (exit 0): the rows completed, their figures and a
    summary.json that says "stopped" are kept.

    \b
    Examples:
      ballplate demo
      ballplate demo --out runs/demo
    """
    import json
    import sys

    from ballplate.control.registry import resolve_name
    from ballplate.experiments import STOPPED_SUMMARY, table2
    from ballplate.plots import plot_positioning
    from ballplate.rig.record import json_safe

    folder = _out_folder(out_dir, "demo")
    names = ("pid", resolve_name("default"))
    progress = _LazyProgress(not quiet, "demo")
    results = []
    try:  # one bar over both controllers' Table 2 runs (simulated seconds)
        for k, name in enumerate(names):
            results.append(table2(name, progress=lambda t, total, k=k: progress(
                k * total + t, len(names) * total)))
    except KeyboardInterrupt as exc:  # Ctrl-C, as `run`: the rows completed kept, exit 0
        _ignore_sigint()
        progress.close()
        part = getattr(exc, "partial", None)
        done = [r for r in (*results, part) if r is not None and r.rows]
        figures = []
        for res in done:
            figures.append(f"fig6_{res.controller}.png")
            plot_positioning(res.runs, folder / figures[-1],
                             title=f"Table 2 runs, controller '{res.controller}' "
                                   "(cf. paper Fig. 6), stopped")
        n = sum(len(r.rows) for r in done)
        _write_json(folder / "summary.json", {
            **STOPPED_SUMMARY, "runs": [r.to_json() for r in done], "completed": n,
            "figures": figures})
        click.echo(f"stopped by SIGINT: {n} of {3 * len(names)} runs completed; "
                   f"run folder {folder}")
        sys.exit(0)
    finally:
        progress.close()
    for res in results:
        click.echo(res.text())
        click.echo("")
        plot_positioning(res.runs, folder / f"fig6_{res.controller}.png",
                         title=f"Table 2 runs, controller '{res.controller}' (cf. paper Fig. 6)")
    pid, best = results
    click.echo(f"{'target mm':>14} | {'pid err X,Y mm':>16} {'settle s':>8} | "
               f"{best.controller + ' err X,Y mm':>16} {'settle s':>8}")
    for a, b in zip(pid.rows, best.rows, strict=True):
        def fmt(r):
            s = r["settling_time_s"]
            return (f"{r['error_mm'][0]:7.2f},{r['error_mm'][1]:<7.2f}  "
                    f"{'-' if s is None else f'{s:.2f}':>8}")
        tgt = f"({a['target_mm'][0]:.0f},{a['target_mm'][1]:.0f})"
        click.echo(f"{tgt:>14} | {fmt(a)} | {fmt(b)}")
    (folder / "summary.json").write_text(
        json.dumps(json_safe({"runs": [r.to_json() for r in results]}), indent=2,
                   allow_nan=False) + "\n")
    click.echo(f"wrote {folder}/ (fig6_{pid.controller}.png, fig6_{best.controller}.png, "
               "summary.json)")


# ---- detect, vision setup ------------------------------------------------------------------
def _rig_detector(rig_path, any_size: bool = False):
    """The detector of a rig file's ``[detector]`` and camera; without a rig file one
    that finds a ball of any colour and polarity with an image radius of 6-60 px."""
    from ballplate.vision.detect import BallDetector

    if not rig_path or any_size:
        return BallDetector(radius_range_px=(6.0, 60.0)), None
    from ballplate.rig.rigfile import load_rig
    from ballplate.vision.camera import Camera

    rig = load_rig(rig_path)
    params = rig.params()
    scene = rig.scene.scene()
    camera = scene.camera(params) if scene is not None else Camera.from_params(params)
    return rig.detector.make(camera, params), rig


@main.command("detect", short_help="Find the ball in images or a video; how well it works.")
@click.argument("source")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig file: camera model and [detector] (default: any ball of 6-60 px).")
@click.option("--truth", "truth_path", type=click.Path(dir_okay=False),
              help="CSV with columns index,u,v (true centres, px): adds error statistics.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
def detect_cmd(source, rig_path, truth_path, as_json) -> None:
    """Run the ball detector on an image, a folder of images (sorted by name) or a video.

    The first frame is searched whole, the next ones in a window around the last
    detection (a whole-frame search after a miss), as the loop does.  Prints how
    many frames have the ball and the median detection time; with --json one
    object {"frames": [{"index", "found", "u", "v", "radius_px", "reason"}, ...],
    "found_pct", "median_ms"} (u, v in full-image OpenCV pixels: the centre of
    pixel row i, column j is at u = j, v = i; null when not found), and with
    --truth also "error": {"n", "missed", "rms_px", "median_px", "max_px",
    "bias_px"}.  Works without a rig file.

    \b
    Examples:
      ballplate detect frame.png
      ballplate detect runs/lab1/video.avi --rig lab.toml --json
      ballplate detect shots/ --truth shots/truth.csv
    """
    import json
    from collections import Counter

    from ballplate.rig.cameras import iter_frames
    from ballplate.vision.sequence import detect_frames, error_stats, load_truth

    truth = load_truth(truth_path) if truth_path else None
    detector, _ = _rig_detector(rig_path)
    detector.warm_up()  # compiled kernels loaded before the first frame is timed
    rep = detect_frames(iter_frames(source), detector)
    out = rep.to_json()
    if truth is not None:
        out["error"] = error_stats(rep, truth)
    if as_json:
        click.echo(json.dumps(out, allow_nan=False))
        return
    n = len(rep.frames)
    click.echo(f"{source}: ball found in {sum(f['found'] for f in rep.frames)} of {n} frames "
               f"({rep.found_pct:.1f} %), median {rep.median_ms:.3f} ms per frame")
    for reason, k in Counter(f["reason"] for f in rep.frames if not f["found"]).most_common(3):
        click.echo(f"  not found in {k} frame(s): {reason}")
    if truth is not None:
        e = out["error"]
        if e["n"]:
            click.echo(f"  centre error over {e['n']} frames: RMS {e['rms_px']:.3f} px, median "
                       f"{e['median_px']:.3f} px, max {e['max_px']:.3f} px, bias "
                       f"({e['bias_px'][0]:+.3f}, {e['bias_px'][1]:+.3f}) px")
        else:
            click.echo("  centre error: no frame with both a detection and a true centre")


@main.group("vision", short_help="The ball's colour and size: learn them from frames.")
def vision_group() -> None:
    """The vision: learn the ball's colour and size from frames (`ballplate vision setup`).

    \b
    Examples:
      ballplate vision setup 0 --rig lab.toml --frames 30
      ballplate detect runs/lab1/video.avi --rig lab.toml
    """


@vision_group.command("setup", short_help="Learn the ball's colour and size; write [detector].")
@click.argument("source")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default="rig.toml",
              show_default=True, help="Rig file to write the [detector] section into "
              "(created with defaults if missing; its camera model sets the expected size).")
@click.option("--background", type=click.Path(dir_okay=False),
              help="An image of the empty plate: the ball is then what differs from it.")
@click.option("--frames", "n_frames", type=click.IntRange(min=1), default=50, show_default=True,
              help="Frames to use from a video, folder or camera.")
def vision_setup_cmd(source, rig_path, background, n_frames) -> None:
    """Learn the ball's colour model and image radius from frames; write [detector].

    SOURCE is an image, a folder of images, a video or a camera index.  With
    --background (a frame of the empty plate) the ball is the round blob that
    differs from it; otherwise the most ball-like round blob the detector finds
    (a ball of any colour, lighter or darker than the plate).  The ball's mean
    colour (Lab) and its size relative to the camera model's prediction for the
    configured ball are written to the rig file's [detector] section (the rest
    of the file is written back with its values).  A ball more than 15 % larger
    or smaller than configured is said (check ball.radius in the parameters).

    \b
    Examples:
      ballplate vision setup 0 --rig lab.toml --frames 30
      ballplate vision setup shots/ --rig lab.toml --background empty.png
    """
    from dataclasses import replace
    from pathlib import Path

    from ballplate.errors import UserError
    from ballplate.rig.cameras import _read_image, iter_frames
    from ballplate.rig.rigfile import RigConfig, load_rig, save_rig
    from ballplate.vision.ballmodel import learn_ball_model
    from ballplate.vision.camera import Camera
    from ballplate.vision.detect import BallDetector

    path = Path(rig_path)
    rig = load_rig(path) if path.exists() else replace(RigConfig(), source=str(path))
    params = rig.params()
    scene = rig.scene.scene()
    camera = scene.camera(params) if scene is not None else Camera.from_params(params)
    detector = BallDetector(camera, params, polarity=rig.detector.polarity)
    bg = _read_image(Path(background)) if background else None
    try:
        model, rep = learn_ball_model((img for _, img in iter_frames(source, n_frames)),
                                      detector, background=bg)
    except ValueError as exc:
        raise UserError(f"{source}: {exc}") from None
    lab = model.lab or (0.0, 0.0, 0.0)
    det = replace(rig.detector, ball_lab=tuple(float(c) for c in lab),
                  radius_scale=model.radius_scale, radius_px=model.radius_px)
    save_rig(replace(rig, detector=det), path, params)
    colour = (f"Lab ({lab[0]:.0f}, {lab[1]:.0f}, {lab[2]:.0f})" if model.lab is not None
              else "none (grey frames)")
    click.echo(f"ball found in {rep['used']} of {rep['frames']} frames: radius "
               f"{model.radius_px:.1f} px ({100 * (model.radius_scale - 1):+.0f} % of the "
               f"camera model's), colour {colour}; wrote [detector] to {path}")
    if abs(model.radius_scale - 1) > 0.15:
        click.echo(f"ballplate: warning: the ball looks {100 * (model.radius_scale - 1):+.0f} % "
                   "the size the parameters give (ball.radius, camera): check them; the "
                   "detector's size gate now follows the measured size", err=True)


# ---- Monte Carlo sweeps and robust tuning (docs/robust.md) ------------------------------------
def _rig_belief(rig_path):
    """The belief (RigParams) and gain overrides of a rig file; defaults without one."""
    from ballplate.model.params import RigParams

    if not rig_path:
        return RigParams(), None
    from ballplate.rig.rigfile import load_rig

    rig = load_rig(rig_path)
    return rig.params(), rig.controller.gains


@main.command("sweep", short_help="Monte Carlo over parameters and faults: a table and plots.")
@click.argument("spec_path", type=click.Path(dir_okay=False))
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Samples run at once (processes).")
@click.option("--engine", type=RegisteredName("sweep_engines"), default="local",
              show_default=True, help="local (process pool) or dask (a cluster).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Sweep folder (default runs/<timestamp>-sweep); an unfinished one resumes.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig file: what the controller believes (parameters, gains).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def sweep_cmd(spec_path, workers, engine, out_dir, rig_path, quiet) -> None:
    """Monte Carlo sweep: each sample a plant drawn from SPEC_PATH's distributions, run closed
    loop with a controller designed from the rig's belief.

    Writes results.csv (a row per sample, appended as samples finish; also results.parquet
    with pyarrow), histograms.png, worst.png, sensitivity.png and summary.json into the
    folder; prints the worst and median figures.  Re-running with the same --out skips the
    samples already in results.csv.  The spec format is in docs/robust.md.

    \b
    Examples:
      ballplate sweep mismatch.toml --workers 2 --out runs/mismatch
      ballplate sweep mismatch.toml --engine dask --workers 4
    """
    from pathlib import Path

    from ballplate.rig.record import run_dir_name
    from ballplate.sweep import (
        load_spec,
        run_sweep,
        sensitivities,
        write_parquet,
        write_plots,
    )

    belief, gains = _rig_belief(rig_path)
    spec = load_spec(spec_path, belief)
    folder = Path(out_dir) if out_dir else Path("runs") / run_dir_name("sweep")
    if quiet:
        res = run_sweep(spec, folder, belief, workers=workers, engine=engine, gains=gains)
    else:
        with click.progressbar(length=spec.samples, label=f"sweep {spec.samples} samples",
                               show_pos=True, show_eta=True) as bar:
            res = run_sweep(spec, folder, belief, workers=workers, engine=engine, gains=gains,
                            progress=bar.update)
    write_parquet(res)
    write_plots(res)
    summary = {**res.summary(), "resumed": res.skipped, "sensitivity": sensitivities(res.rows),
               "worst": res.worst("final_error_mm", 5)}
    _write_json(folder / "summary.json", summary)
    click.echo(f"{len(res.rows)} samples ({res.skipped} from an earlier run) in {folder}")
    for m in ("final_error_mm", "settling_s", "overshoot_pct"):
        click.echo(f"  {m:16s} worst {summary[m]['worst']:.4g}  median "
                   f"{summary[m]['median']:.4g}")
    click.echo(f"  ball lost in {summary['ball_lost']}, failed: {summary['failures']}")


@main.command("tune", short_help="Gains that hold across the rig's uncertainty, with margins.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig file: the belief (parameters, gains); --write stores the gains there.")
@click.option("--identified", "identified_path", type=click.Path(dir_okay=False),
              help="`ballplate identify --json` output: values and 95 % intervals (default: "
                   "latency 20-80 ms, friction x0.5-3, solid or hollow ball, motor gain "
                   "+-10 %, 1 px calibration noise).")
@click.option("--samples", type=click.IntRange(min=1), default=12, show_default=True,
              help="Plants drawn from the uncertainty (the same for every candidate).")
@click.option("--corners", type=click.IntRange(min=0), default=0, show_default=True,
              help="Plants at corners of the uncertainty's ranges, scored besides --samples.")
@click.option("--vision", is_flag=True,
              help="Run the candidates with the camera in the loop (slower; the fast path's "
                   "assumed 0.25 mm noise punishes stiff gains).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--controllers", default="pid,lqr", show_default=True,
              help="Which to tune: pid (the paper's), lqr (the default).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Folder for tune.json (default runs/<timestamp>-tune).")
@click.option("--write", is_flag=True, help="Store the chosen gains in the --rig file.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
def tune_cmd(rig_path, identified_path, samples, corners, vision, seed, controllers, workers,
             out_dir, write, as_json) -> None:
    """Design PID and LQR gains by a small search over each design's knobs, scoring every
    candidate by its worst Table 2 figures over plants drawn from the rig's uncertainty;
    print the gain, phase and delay margins and the predicted figures (docs/robust.md).

    \b
    Examples:
      ballplate tune --samples 8
      ballplate tune --rig lab.toml --identified identified.json --write
      ballplate tune --rig lab.toml --samples 12 --corners 8 --vision --workers 2
    """
    import json

    from ballplate.rig.record import json_safe
    from ballplate.tune import load_identified, merged_gains, tune, write_gains

    names = [c.strip() for c in controllers.split(",") if c.strip()]
    bad = [n for n in names if n not in ("pid", "lqr")]
    if bad or not names:
        raise UserError(f"--controllers: '{bad[0] if bad else controllers}' is not one of "
                        "pid, lqr")
    if write and not rig_path:
        raise UserError("--write needs --rig PATH (the rig file to store the gains in)")
    belief, base = _rig_belief(rig_path)
    dists = None
    if identified_path:
        belief, dists = load_identified(identified_path, belief)
    folder = _out_folder(out_dir, "tune")
    res = tune(belief, dists, samples=samples, seed=seed, controllers=names, workers=workers,
               corners=corners, vision=vision)
    out = {"uncertainty": "identified" if dists else "default", "samples": samples,
           "corners": corners, "vision": vision, "seed": seed,
           "controllers": [t.to_json() for t in res]}
    _write_json(folder / "tune.json", out)
    if write:
        write_gains(rig_path, merged_gains(res, base))
    if as_json:
        click.echo(json.dumps(json_safe(out), allow_nan=False))
        return
    for t in res:
        p = t.figures
        click.echo(f"{t.controller}: {t.chosen.label()}  score {t.score:.3f} (design's gains "
                   f"{t.default_score:.3f}; <= 1 meets the targets)")
        click.echo(f"  predicted over {p['samples']} plants: worst error {p['worst_error_mm']} mm, "
                   f"settling {p['worst_settling_s']} s, overshoot {p['worst_overshoot_pct']} %; "
                   f"ball lost {p['ball_lost']}, failed {p['failures']}")
        n = t.nominal
        click.echo(f"  Table 2 on the belief: error {n['worst_error_mm']} mm, settling "
                   f"{n['worst_settling_s']} s, overshoot {n['worst_overshoot_pct']} %")
        click.echo(f"  margins: {t.margins.text()}")
    click.echo(f"wrote {folder / 'tune.json'}" + (f"; gains stored in {rig_path}" if write
                                                   else ""))
