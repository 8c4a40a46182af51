"""Device profiles: the shipped YAML files load, and bad files are named by file, line and field."""

import math
from pathlib import Path

import pytest

from piezod.errors import ParameterError, ProfileError
from piezod.model import BoucWenParams, classify
from piezod.model.profile import PROFILES_DIR, load_profile, parse_profile

LAB_TEXT = (PROFILES_DIR / "lab-plate.yaml").read_text()


def write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


@pytest.mark.parametrize("name", ["lab-plate", "paper-table1", "paper-example1", "paper-example2"])
def test_shipped_profiles_load(name):
    prof = load_profile(name)
    assert prof.name == name
    assert prof.path == PROFILES_DIR / f"{name}.yaml"
    assert prof.source


def test_lab_plate_is_the_documented_default():
    prof = load_profile("lab-plate")
    assert prof.voltage_range_v == (-10.0, 10.0)
    assert classify(prof.params).bw_class == "I"


def test_table1_is_as_printed():
    p = load_profile("paper-table1").params
    # seed Table 1
    assert p.as_dict() == dict(alpha=0.3575, k=1.9567e5, D=1.7339e-6, A=1.0, beta=0.0364, gamma=0.0272, n=1.0)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ProfileError, match="nope.yaml: file not found"):
        load_profile(tmp_path / "nope.yaml")


def test_out_of_domain_parameter_names_file_line_and_field(tmp_path):
    text = LAB_TEXT.replace("  D: 1.0", "  D: -1")
    path = write(tmp_path, text)
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    e = err.value
    assert (e.field, e.line) == ("bouc_wen.D", line_of(text, "  D: -1"))
    assert str(e).startswith(f"{path}:{e.line}: bouc_wen.D:") and "D > 0" in str(e)


def test_beta_plus_gamma_zero_is_named(tmp_path):
    text = LAB_TEXT.replace("gamma: 0.08", "gamma: -0.12")
    with pytest.raises(ProfileError, match=r"bouc_wen.beta \+ gamma: .*!= 0"):
        load_profile(write(tmp_path, text))


def test_bad_yaml_names_the_line(tmp_path):
    text = LAB_TEXT.replace("  k: 18.0", "  k: [18.0")
    with pytest.raises(ProfileError, match="not valid YAML") as err:
        load_profile(write(tmp_path, text))
    assert err.value.line is not None and err.value.line >= line_of(text, "k: [18.0")


@pytest.mark.parametrize(
    ("edit", "field", "needle"),
    [
        (("gamma: 0.08", "gama: 0.08"), "bouc_wen.gama", "gama:"),
        (("  n: 1.0", "  n: .nan"), "bouc_wen.n", "n: .nan"),
        (("  n: 1.0", "  n: many"), "bouc_wen.n", "n: many"),
        (("  k: 18.0", "  k: .inf"), "bouc_wen.k", "k: .inf"),
        (("z_init: 0.0", "z_init: .inf"), "z_init", "z_init"),
        (("[-10.0, 10.0]", "[-10.0, .nan]"), "voltage_range_v.1", "voltage_range_v"),
        (("spec: 1", "spec: 4"), "spec", "spec: 4"),
        (("[-10.0, 10.0]", "[10.0, -10.0]"), "voltage_range_v", "voltage_range_v"),
        (("position: nm", "position: um"), "units.position", "units:"),
    ],
)
def test_field_errors_are_named(tmp_path, edit, field, needle):
    text = LAB_TEXT.replace(*edit)
    assert text != LAB_TEXT
    with pytest.raises(ProfileError) as err:
        load_profile(write(tmp_path, text))
    assert err.value.field == field
    assert err.value.line == line_of(text, needle)


def test_a_non_finite_parameter_is_refused_by_the_parameters_own_check(tmp_path):
    # one check for the seven numbers: BoucWenParams's, the same words as a direct construction
    text = LAB_TEXT.replace("  alpha: 0.7", "  alpha: .nan")
    with pytest.raises(ProfileError, match=r"bouc_wen.alpha: alpha = nan violates a finite number"):
        load_profile(write(tmp_path, text))
    with pytest.raises(ParameterError, match=r"alpha = nan violates a finite number"):
        BoucWenParams(math.nan, 18.0, 1.0, 1.0, 0.12, 0.08, 1.0)


def test_newer_spec_is_refused_not_guessed(tmp_path):
    with pytest.raises(ProfileError, match="spec 4 is newer than this piezod understands"):
        load_profile(write(tmp_path, LAB_TEXT.replace("spec: 1", "spec: 4")))


def test_missing_field_is_named():
    text = LAB_TEXT.replace("  n: 1.0\n", "")
    with pytest.raises(ProfileError, match="bouc_wen.n: required field is missing"):
        parse_profile(text, "mem.yaml")


def test_not_a_mapping():
    with pytest.raises(ProfileError, match="a YAML mapping is needed, got list"):
        parse_profile("- 1\n- 2\n", "list.yaml")
