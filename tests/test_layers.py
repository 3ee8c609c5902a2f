"""The layers of the package (docs/develop.md): what each subpackage may import.

Two checks.  Static: every ``import`` statement in a module, at any depth
(function-level imports included), names only packages its layer may use.
Dynamic: importing every pure-maths module in a fresh interpreter loads no
OpenCV, matplotlib or pyserial module.  Modules are found by walking the
packages, so a new module is checked without editing this test.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "ballplate"

# ballplate modules and subpackages each layer may import (besides third-party libraries)
CORE = {"ballplate", "ballplate.units", "ballplate.errors", "ballplate.registry",
        "ballplate.alarms", "ballplate.interfaces", "ballplate.results", "ballplate.config",
        "ballplate._lazy", "ballplate.cache"}
ALLOWED = {
    "model": CORE | {"ballplate.model"},
    "vision": CORE | {"ballplate.model", "ballplate.vision"},
    "control": CORE | {"ballplate.model", "ballplate.control"},
}
# third-party modules that only the I/O layers may import
IO_LIBS = {"cv2", "matplotlib", "serial"}
# modules of the pure layers that are image work on top of the geometry: OpenCV allowed
IMAGE_WORK = {"ballplate.vision.detect", "ballplate.vision.drift", "ballplate.vision.targets",
              "ballplate.vision.pinhole", "ballplate.vision.ballmodel"}


def _modules(layer: str) -> list[tuple[str, Path]]:
    out = []
    for path in sorted((SRC / layer).rglob("*.py")):
        rel = path.relative_to(SRC.parent).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        out.append((name, path))
    return out


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            if node.module == "ballplate":  # from ballplate import units, errors, ...
                found += [(node.lineno, f"ballplate.{a.name}") for a in node.names]
    return found


def _allowed(module: str, allowed: set[str]) -> bool:
    if module == "ballplate":
        return True
    return any(module == a or module.startswith(a + ".") for a in allowed - {"ballplate"})


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_each_layer_imports_only_what_it_may(layer):
    bad = []
    for name, path in _modules(layer):
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top == "ballplate" and not _allowed(mod, ALLOWED[layer]):
                bad.append(f"{path.relative_to(SRC.parent)}:{line} imports {mod}")
            if top in IO_LIBS and not (top == "cv2" and name in IMAGE_WORK):
                # a function-level import of an I/O library inside the maths is still a leak
                # of a role: the pure layers call it through the layer above instead
                if not _lazy_exception(name, top):
                    bad.append(f"{path.relative_to(SRC.parent)}:{line} imports {mod}")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def _lazy_exception(module: str, lib: str) -> bool:
    """Function-level OpenCV kept in the geometry for one optional helper (lens undistortion)."""
    return module == "ballplate.vision.calibrate" and lib == "cv2"


def test_model_never_imports_the_rig_vision_or_control():
    for name, path in _modules("model"):
        for line, mod in _imports(path):
            assert not mod.startswith(("ballplate.rig", "ballplate.vision", "ballplate.control",
                                       "ballplate.loop", "ballplate.cli")), (
                f"{name}:{line} imports {mod}")


def test_importing_the_maths_loads_no_opencv_matplotlib_or_serial():
    pure = [name for layer in ALLOWED for name, _ in _modules(layer) if name not in IMAGE_WORK
            and name != "ballplate.vision.render"]
    pure += ["ballplate", "ballplate.errors", "ballplate.units", "ballplate.interfaces"]
    code = (
        "import importlib, json, sys\n"
        f"mods = {pure!r}\n"
        "out = {}\n"
        "for m in mods:\n"
        "    importlib.import_module(m)\n"
        "    out[m] = sorted(k for k in sys.modules if k.split('.')[0] in "
        f"{sorted(IO_LIBS)!r})\n"
        "print(json.dumps(out))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(res.stdout)
    assert len(loaded) == len(pure)
    leaks = {m: v for m, v in loaded.items() if v}
    assert not leaks, f"importing these loaded I/O modules: {leaks}"


def test_the_command_line_help_imports_no_numerics():
    """``ballplate --help`` stays fast: the CLI imports the maths only inside commands."""
    code = (
        "import sys\n"
        "from click.testing import CliRunner\n"
        "from ballplate.cli import main\n"
        "r = CliRunner().invoke(main, ['--help'])\n"
        "assert r.exit_code == 0, r.output\n"
        "heavy = [m for m in ('numpy', 'scipy', 'numba', 'cv2', 'control', 'matplotlib') "
        "if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "", f"'ballplate --help' imported {res.stdout.strip()}"


def test_the_default_controller_is_designed_without_python_control_or_matplotlib():
    """Start-up path of ``simulate``: python-control (about 1 s, it loads matplotlib) stays out."""
    code = (
        "import sys\n"
        "from ballplate.control.registry import make_controller\n"
        "from ballplate.model.params import RigParams\n"
        "make_controller('default', RigParams())\n"
        "print(','.join(m for m in ('control', 'matplotlib') if m in sys.modules))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "", f"designing the default controller imported {res.stdout}"
