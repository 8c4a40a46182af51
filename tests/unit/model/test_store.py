"""The profile store (piezod.model.store): names never paths, the active choice written atomically,
unusable files reported with the loader's file:line: field message, unique ordered names."""

import dataclasses

import pytest

from piezod.model.profile import load_profile, write_profile
from piezod.model.store import ProfileStore, StoreError

LAB = load_profile("lab-plate")


def test_add_names_in_order_and_uniquely(tmp_path):
    store = ProfileStore(tmp_path / "s")
    assert store.names() == [] and store.active() is None and store.list() == []
    a = store.add(LAB, "lab plate/../x")
    b = store.add(dataclasses.replace(LAB, name="other"), "lab plate/../x")
    assert a != b and store.names() == sorted([a, b]) and a < b
    assert "/" not in a and ".." not in a and a.endswith("-lab-plate-.-x")
    assert store.load(b).name == "other"


def test_active_round_trips_and_names_only_what_exists(tmp_path):
    store = ProfileStore(tmp_path)
    write_profile(tmp_path / "p1.yaml", LAB)
    store.set_active("p1")
    assert store.active() == "p1" and ProfileStore(tmp_path).active() == "p1"
    assert not (tmp_path / ".active.tmp").exists()
    with pytest.raises(StoreError) as exc:
        store.set_active("p2")
    assert exc.value.code == "no_such_profile" and "p1" in exc.value.message
    (tmp_path / "active").write_text("../../etc/passwd\n")
    assert store.active() is None  # a file that does not name a store entry is no choice


@pytest.mark.parametrize("name", ["", ".x", "../x", "a/b", "a" * 129, "a b", None, 3, "x\n"])
def test_a_name_is_never_a_path(tmp_path, name):
    with pytest.raises(StoreError) as exc:
        ProfileStore(tmp_path).path(name)
    assert exc.value.code == "bad_name"


def test_unusable_profiles_say_why(tmp_path):
    store = ProfileStore(tmp_path)
    write_profile(tmp_path / "good.yaml", LAB)
    (tmp_path / "bad.yaml").write_text((tmp_path / "good.yaml").read_text().replace("D: 1.0", "D: -1.0"))
    (tmp_path / "ex1.yaml").write_text(load_profile("paper-example1").path.read_text())
    (tmp_path / "garbage.yaml").write_bytes(b"\x00\xff: [")
    listed = {p.name: p for p in store.list()}
    assert listed["good"].profile is not None and listed["good"].error is None
    assert "bad.yaml" in listed["bad"].error and "D = -1.0 violates D > 0" in listed["bad"].error
    assert listed["garbage"].profile is None and "garbage.yaml" in listed["garbage"].error
    assert listed["ex1"].profile is not None  # it loads ...
    with pytest.raises(StoreError, match="NOT BIBO stable"):
        store.usable("ex1")  # ... but is not offered for use
    assert store.usable("good").name == "lab-plate"
    assert store.mapping("good")["bouc_wen"] == LAB.params.as_dict()
