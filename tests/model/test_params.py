"""Tests of ballplate.params: paper values, derived values, TOML round trip, errors, rate checks."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from ballplate import (
    BallParams,
    CameraParams,
    ImperfectionParams,
    ParamsError,
    RatesParams,
    RigParams,
)
from ballplate.config import field_specs
from ballplate.model.params import PAPER_M_MM
from ballplate.units import projection_mm_to_m


def test_defaults_are_the_papers_rig():
    p = RigParams()
    assert p.linkage.crank_radius == (0.023, 0.023)  # paper: d1 = d2 = 23 mm
    assert p.linkage.lever_arm == (0.098, 0.098)  # paper: L1 = L2 = 98 mm
    assert p.ball.inertia_ratio == 0.4  # the 7/5 of eq. 4
    np.testing.assert_allclose(p.camera.matrix, projection_mm_to_m(PAPER_M_MM))  # eq. 10
    assert p.camera.matrix[2, 3] == 1.0
    assert (p.camera.width, p.camera.height) == (640, 480)


def test_documented_derived_values():
    p = RigParams()
    # steel ball of the stated radius (7850 kg/m^3)
    assert p.ball.mass == pytest.approx(7850 * 4 / 3 * math.pi * p.ball.radius**3, rel=1e-3)
    # 300 x 300 x 5 mm slab about a tilt axis: m (a^2 + t^2) / 12
    assert p.plate.inertia == pytest.approx(p.plate.mass * (0.3**2 + 0.005**2) / 12, rel=1e-3)
    assert p.ball.inertia == pytest.approx(0.4 * p.ball.mass * p.ball.radius**2)
    assert p.encoder.counts_per_rev == 4000
    assert p.encoder.resolution == pytest.approx(2 * math.pi / 4000)
    assert p.physics_dt == 1e-3 and p.steps_per_inner == 2 and p.inner_dt == 2e-3
    np.testing.assert_allclose(p.linkage.ratio, [23 / 98, 23 / 98])


def test_ideal_switches_every_imperfection_off():
    p = RigParams().ideal()
    for f in fields(ImperfectionParams):
        value = getattr(p.imperfections, f.name)
        assert not np.any(np.asarray(value)), f.name
    assert p.camera.noise_sigma == 0.0
    assert RigParams().imperfections != p.imperfections  # the default rig has them on


def test_toml_round_trip(tmp_path):
    for p in (RigParams(), RigParams().ideal(),
              RigParams().replace(ball=BallParams(radius=0.02, mass=0.01, inertia_ratio=2 / 3),
                                  imperfections=replace(ImperfectionParams(),
                                                        level_offset=(-2e-3, 4e-3)))):
        path = tmp_path / "rig.toml"
        p.save_toml(path)
        q = RigParams.load_toml(path)
        assert q == p
        assert "SI units" in path.read_text()


def test_partial_file_keeps_defaults(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[ball]\nradius = 0.02\n\n[rates]\nphysics_hz = 2000\n")
    p = RigParams.load_toml(path)
    assert p.ball.radius == 0.02 and p.ball.mass == BallParams().mass
    assert p.rates.physics_hz == 2000.0 and p.steps_per_inner == 4


@pytest.mark.parametrize(
    "text,key",
    [
        ("[ball]\nradiuss = 0.02\n", "ball.radiuss"),
        ("[bal]\nradius = 0.02\n", "bal"),
        ("[ball]\nradius = 'big'\n", "ball.radius"),
        ("[ball]\nmass = -1.0\n", "ball.mass"),
        ("[imperfections]\nlevel_offset = [0.001]\n", "imperfections.level_offset"),
        ("[imperfections]\nencoder_quantisation = 1\n", "imperfections.encoder_quantisation"),
        ("[encoder]\nlines = 10.5\n", "encoder.lines"),
        ("ball = 3\n", "ball"),
    ],
)
def test_bad_file_error_names_the_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ParamsError) as info:
        RigParams.load_toml(path)
    msg = str(info.value)
    assert str(path) in msg and key in msg
    assert "\n" not in msg


def test_unreadable_or_malformed_file(tmp_path):
    with pytest.raises(ParamsError, match="cannot read"):
        RigParams.load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "syntax.toml"
    bad.write_text("[ball\nradius = 1\n")
    with pytest.raises(ParamsError, match="not valid TOML"):
        RigParams.load_toml(bad)


def test_negative_values_allowed_only_where_meaningful(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[imperfections]\nlevel_offset = [-0.002, 0.001]\n")
    assert RigParams.load_toml(path).imperfections.level_offset == (-0.002, 0.001)


def test_physics_is_an_integer_multiple_of_the_inner_rate_the_camera_any_rate():
    with pytest.raises(ParamsError, match="rates.physics_hz.*integer multiple.*rates.inner_hz"):
        RigParams(rates=RatesParams(physics_hz=1000.0, inner_hz=300.0))
    assert RigParams(camera=CameraParams(fps=60.0)).camera.period == pytest.approx(1 / 60)
    with pytest.raises(ParamsError, match="camera.fps = 600 must be at most rates.inner_hz"):
        RigParams(camera=CameraParams(fps=600.0))
    with pytest.raises(ParamsError, match="positive"):
        RigParams(rates=RatesParams(physics_hz=0.0))
    with pytest.raises(ParamsError, match="integer multiple"):
        RigParams(rates=RatesParams(physics_hz=400.0, inner_hz=500.0))  # below the inner rate
    ok = RigParams(rates=RatesParams(physics_hz=2000.0, inner_hz=500.0),
                   camera=CameraParams(fps=25))
    assert ok.steps_per_inner == 4 and ok.inner_dt == 2e-3


def test_rate_error_from_a_file_names_the_file(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[rates]\ninner_hz = 300\n")
    with pytest.raises(ParamsError) as info:
        RigParams.load_toml(path)
    assert str(path) in str(info.value) and "rates.inner_hz" in str(info.value)


SOURCE_WORDS = ("paper", "eq.", "table", "datasheet", "assumption", "derived", "vendor",
                "issue")


def _leaf_specs():
    """``(dotted name, FieldSpec)`` of every parameter of RigParams, sections unrolled."""
    out = []
    for sec in field_specs(RigParams):
        if sec.is_section:
            out += [(f"{sec.name}.{sp.name}", sp) for sp in field_specs(type(sec.default))]
        else:
            out.append((sec.name, sec))
    return out


@pytest.mark.parametrize(("name", "spec"), _leaf_specs(), ids=[n for n, _ in _leaf_specs()])
def test_every_parameter_says_where_it_comes_from(name, spec):
    """Each parameter's metadata says where its value comes from (the paper, a datasheet,
    a vendor, or an assumption with its reason), what it is and, if a number, its unit."""
    assert spec.source and any(w in spec.source.lower() for w in SOURCE_WORDS), \
        f"{name}: no source"
    assert spec.doc, f"{name}: no description"
    if not isinstance(spec.default, bool | str):
        assert spec.unit, f"{name}: no unit"


@pytest.mark.parametrize("section", [sp for sp in field_specs(RigParams) if sp.is_section],
                         ids=lambda sp: sp.name)
def test_docstrings_list_every_parameter_with_its_source(section):
    """The numpydoc Attributes section is generated from the same metadata."""
    cls = type(section.default)
    doc = cls.__doc__
    assert "Attributes\n----------" in doc
    for sp in field_specs(cls):
        assert f"\n{sp.name} : " in doc, f"{cls.__name__}.{sp.name} is not documented"
        assert sp.source.rstrip(".")[:30] in " ".join(doc.split()), sp.name
