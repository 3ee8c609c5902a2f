"""Fixtures of the Gymnasium tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def offscreen(monkeypatch):
    """matplotlib on Agg, asked for by MPLBACKEND: ``render_mode="human"`` draws off-screen
    (the checker makes a human env of every env: ``metadata["render_modes"]``)."""
    matplotlib = pytest.importorskip("matplotlib")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    matplotlib.use("Agg")
