"""Fixed-seed runs give the same bits as recorded (tests/data/fingerprints.json).

The plant rollouts, rendered frames and detections are the same bits as
before the package was laid out by role; the closed loops are the bits
recorded after the one deliberate change (the one board firmware), the
calibration after its own (issue 10: the deterministic robust DLT) and the batch
after its own (issue 13: vectorised batch kernel, the last bits of each step),
the loops with the camera after the compiled one-ball localisation (issue 13: the
last bits of the located positions) and the LQR's loops after theirs (issue 12:
the command low-passed at rest; then that low-pass waiting ``rest_dwell`` near the
target).  The
bits depend on the builds of numpy, SciPy, numba and OpenCV: with other
versions than the recorded ones the comparison is skipped, saying why.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fingerprints import fingerprints, versions  # tests/ is on sys.path (pytest)

DATA = json.loads((Path(__file__).parent / "data" / "fingerprints.json").read_text())


@pytest.fixture(scope="module")
def now():
    if versions() != DATA["versions"]:
        pytest.skip(f"fingerprints recorded with {DATA['versions']}, running {versions()}")
    return fingerprints()


def test_unchanged_parts_are_the_same_bits_as_before_the_refactor(now):
    same = [k for k in DATA["before"] if k not in DATA["changed_on_purpose"]]
    assert len(same) >= 4  # the single-rollout plant (2), the frames and the detections
    assert {k: now[k] for k in same} == {k: DATA["before"][k] for k in same}


def test_closed_loops_are_the_recorded_bits(now):
    assert now == DATA["now"]
    # the recorded change is real: the closed loops differ from before, the rest does not
    assert all(DATA["now"][k] != DATA["before"][k] for k in DATA["changed_on_purpose"])


def test_same_seed_gives_the_same_run_twice(now):
    assert fingerprints() == now
