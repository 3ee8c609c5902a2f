"""What a fresh ``ballplate simulate`` imports: not the slow modules it does not need
(scipy.signal, ~1 s; matplotlib.pyplot, ~0.5 s), in a process of its own."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path


def test_simulate_does_not_import_scipy_signal_or_pyplot(tmp_path):
    code = textwrap.dedent(f"""
        import sys
        from ballplate.cli import main
        try:
            main(["simulate", "--target", "20,10", "--duration", "2", "--controller", "lqr",
                  "--out", {str(tmp_path / "run")!r}])
        except SystemExit as e:
            assert not e.code, e.code
        print(sorted(m for m in ("scipy.signal", "matplotlib.pyplot") if m in sys.modules))
    """)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout
    assert (tmp_path / "run" / "path.png").is_file()  # the plots were drawn
    assert out.strip().splitlines()[-1] == "[]"
