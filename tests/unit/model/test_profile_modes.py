"""Spec 3 profiles: several modes with residues; every older file keeps loading
(docs/profiles.md#spec-3-several-modes)."""

import dataclasses

import numpy as np
import pytest
import yaml

from piezod.errors import ProfileError
from piezod.model.dynamic import StageMode, continuous
from piezod.model.profile import Dynamics, load_profile, parse_mapping, profile_mapping, write_profile

LAB = load_profile("lab-plate")
TWO = (StageMode(1800.0, 0.02, 0.8), StageMode(5200.0, 0.05, 0.2))


def with_dynamics(dyn: Dynamics):
    return dataclasses.replace(LAB, dynamics=dyn)


def test_the_writer_picks_the_lowest_spec_that_holds_the_profile(tmp_path):
    cases = [(Dynamics(), 1, None), (Dynamics(0.0, 2e-5, StageMode(2500.0, 0.03)), 2, "mode"),
             (Dynamics(2e-5, 6.75e-5, TWO), 3, "modes")]
    for dyn, spec, key in cases:
        path = write_profile(tmp_path / f"p{spec}.yaml", with_dynamics(dyn))
        raw = yaml.safe_load(path.read_text())
        assert raw["spec"] == spec
        assert key is None or key in raw["dynamics"]
        back = load_profile(path)
        assert back.dynamics == dyn  # the round trip is exact


def test_a_one_mode_profile_reads_the_same_as_a_spec_2_file():
    m = profile_mapping(with_dynamics(Dynamics(0.0, 2e-5, StageMode(2500.0, 0.03))))
    as_list = {**m, "spec": 3, "dynamics": {"lag_s": 0.0, "delay_s": 2e-5,
                                            "modes": [{"frequency_hz": 2500.0, "damping_ratio": 0.03, "residue": 1.0}]}}
    assert parse_mapping(m).dynamics == parse_mapping(as_list).dynamics
    assert parse_mapping(m).dynamics.mode == StageMode(2500.0, 0.03)


@pytest.mark.parametrize("edit, needle", [
    ({"modes": [{"frequency_hz": 1800.0, "damping_ratio": 0.02, "residue": 0.8},
                {"frequency_hz": 5200.0, "damping_ratio": 0.05, "residue": 0.1}]}, "sum to 0.9"),
    ({"modes": [{"frequency_hz": 1800.0, "damping_ratio": 0.02, "residue": 1.0},
                {"frequency_hz": 5200.0, "damping_ratio": 0.05, "residue": 0.0}]}, "must not be 0"),
    ({"modes": [{"frequency_hz": 1e3 * (i + 1), "damping_ratio": 0.02, "residue": 0.2} for i in range(5)]},
     "at most 4"),
    ({"modes": [{"frequency_hz": 1800.0, "damping_ratio": 0.02}]}, "residue"),
    ({"mode": {"frequency_hz": 1800.0, "damping_ratio": 0.02},
      "modes": [{"frequency_hz": 1800.0, "damping_ratio": 0.02, "residue": 1.0}]}, "not both"),
    ({"modes": [{"frequency_hz": float("nan"), "damping_ratio": 0.02, "residue": 1.0}]}, "frequency_hz"),
])
def test_bad_modes_are_named(edit, needle):
    m = profile_mapping(LAB)
    m["spec"] = 3
    m["dynamics"] = {"lag_s": 0.0, "delay_s": 0.0, **edit}
    with pytest.raises(ProfileError, match="dynamics") as err:
        parse_mapping(m, "x.yaml")
    assert needle in str(err.value)


def test_modes_need_spec_3():
    m = profile_mapping(with_dynamics(Dynamics(0.0, 0.0, TWO)))
    m["spec"] = 2
    with pytest.raises(ProfileError, match="modes needs spec: 3"):
        parse_mapping(m, "x.yaml")


def test_the_modal_sum_has_unit_static_gain_and_its_residues_at_the_peaks():
    """G(0) = Σ r_i = 1; with well separated light modes |G(jω_i)| ≈ r_i/(2ζ_i) (each mode's own peak)."""
    A, B, C = continuous(2e-5, modes=TWO)
    G = lambda w: C @ np.linalg.solve(1j * w * np.eye(A.shape[0]) - A, B)  # noqa: E731
    assert G(0.0).real == pytest.approx(1.0, rel=1e-12)
    for m in TWO:
        w = m.omega_rad_s
        lag = abs(1 / (1 + 1j * w * 2e-5))
        assert abs(G(w)) == pytest.approx(lag * m.residue / (2 * m.damping_ratio), rel=0.08)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_junk = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                  st.text(max_size=8), st.lists(st.integers(), max_size=3))
_mode = st.dictionaries(st.sampled_from(["frequency_hz", "damping_ratio", "residue", "q", "gain"]), _junk,
                        max_size=5)


@settings(max_examples=300, deadline=None)
@given(modes=st.one_of(_junk, st.lists(_mode, max_size=6)), lag=_junk, delay=_junk)
def test_any_dynamics_mapping_loads_or_is_refused_by_name(modes, lag, delay):
    """A careless or hostile profile's dynamics: either a profile whose modes hold every constraint
    (none — ``modes: null`` is a static profile — or 1–4, residues non-zero, |r| ≤ 10, summing to 1,
    f > 0, 0 < ζ ≤ 10) or a ProfileError naming the file — never another exception."""
    m = profile_mapping(LAB)
    m["spec"] = 3
    m["dynamics"] = {"lag_s": lag, "delay_s": delay, "modes": modes}
    try:
        p = parse_mapping(m, "hostile.yaml")
    except ProfileError as exc:
        assert "hostile.yaml" in str(exc)
        return
    ms = p.dynamics.modes
    assert len(ms) <= 4 and (modes is None) == (not ms)
    assert not ms or abs(sum(x.residue for x in ms) - 1.0) <= 1e-6
    assert all(x.frequency_hz > 0 and 0 < x.damping_ratio <= 10 and x.residue != 0 and abs(x.residue) <= 10
               for x in ms)
    assert 0 <= p.dynamics.lag_s <= 1 and 0 <= p.dynamics.delay_s <= 1
