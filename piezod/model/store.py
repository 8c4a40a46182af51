"""A profile store per axis: a folder of profile files, one of them active (docs/daemon.md#the-profile-store).

Layout: ``<dir>/<NAME>.yaml`` for each profile (the file ``piezocal identify`` writes, or any valid
profile copied in), and ``<dir>/active`` holding the active NAME on one line, written atomically
(a temporary file renamed over it, then fsync), so a crash leaves the old choice or the new one,
never half of either. ``add`` names a new profile uniquely and in order:
``<YYYYmmddTHHMMSS>-<NNN>-<stem>``. Names are 1–128 characters of ``A–Z a–z 0–9 . _ -``
starting with a letter or digit: never a path.

Errors (``StoreError``) carry a code and say what is wrong: ``no_such_profile`` (with the names the
store has), ``bad_profile`` (the profile loader's file:line: field message), ``bad_name``.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

from piezod import inputs
from piezod.errors import PiezodError, ProfileError
from piezod.model.check import check_profile
from piezod.model.profile import Profile, load_profile, write_profile

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
ACTIVE = "active"


class StoreError(PiezodError, ValueError):
    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(message)


def _bad_profile(path: str, message: str, **_) -> StoreError:
    return StoreError("bad_profile", f"{path}: {message}")


@dataclass(frozen=True)
class StoredProfile:
    """One entry of ``ProfileStore.list``: the store name, and what its file says (or why it cannot
    be loaded)."""

    name: str
    active: bool
    profile: Profile | None
    error: str | None

    def as_dict(self) -> dict:
        p = self.profile
        doc = {"name": self.name, "active": self.active, "ok": p is not None, "error": self.error}
        if p is not None:
            prov = p.provenance or {}
            doc.update({"profile": p.name, "source": p.source, "date": prov.get("date"), "fit": prov.get("fit"),
                        "mode": p.dynamics.modes[0].as_dict() if len(p.dynamics.modes) == 1 else None,
                        "modes": [{**m.as_dict(), "residue": m.residue} for m in p.dynamics.modes]})
        return doc


class ProfileStore:
    """The store in ``directory`` (created on first use)."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)

    def _check_name(self, name) -> str:
        if type(name) is not str or not NAME_RE.fullmatch(name):
            raise StoreError("bad_name", f"profile name {str(name)[:140]!r}: 1-128 characters of A-Z a-z 0-9 . _ -, "
                             "starting with a letter or digit")
        return name

    def names(self) -> list[str]:
        """The stored names, in order (``add`` names sort by date)."""
        if not self.dir.is_dir():
            return []
        return sorted(p.stem for p in self.dir.glob("*.yaml") if NAME_RE.fullmatch(p.stem))

    def path(self, name: str) -> Path:
        """The file of ``name``; StoreError ``no_such_profile`` naming what the store has."""
        path = self.dir / f"{self._check_name(name)}.yaml"
        if not path.is_file():
            have = self.names()
            listed = ", ".join(have[-10:]) if have else "none"
            raise StoreError("no_such_profile", f"no profile {name!r} in the store {self.dir} (it has: {listed})")
        return path

    def load(self, name: str) -> Profile:
        """The validated profile ``name``; StoreError ``bad_profile`` with the loader's message."""
        try:
            return load_profile(self.path(name))
        except ProfileError as exc:
            raise StoreError("bad_profile", str(exc)) from None

    def usable(self, name: str) -> Profile:
        """``load``, then ``piezocal check``'s verdict: a profile that is not BIBO stable on its range
        is refused (StoreError ``bad_profile``)."""
        profile = self.load(name)
        check = check_profile(profile)
        if not check.ok:
            raise StoreError("bad_profile", f"{self.path(name)}: {check.verdict}")
        return profile

    def mapping(self, name: str) -> dict:
        """The profile as its file holds it (``bouc_wen`` and all), after it validated."""
        self.load(name)
        path = str(self.path(name))
        data, _ = inputs.load_yaml(inputs.read_text(path, inputs.PROFILE, _bad_profile), path, _bad_profile)
        return data

    def list(self) -> list[StoredProfile]:
        active = self.active()
        out = []
        for name in self.names():
            try:
                out.append(StoredProfile(name, name == active, self.load(name), None))
            except StoreError as exc:
                out.append(StoredProfile(name, name == active, None, exc.message))
        return out

    def add(self, profile: Profile, stem: str, header: str = "") -> str:
        """Save ``profile`` under a new unique, ordered name; returns the name."""
        stem = re.sub(r"\.{2,}", ".", re.sub(r"[^A-Za-z0-9._-]", "-", stem)).strip(".-")[:64] or "profile"
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S")
        for n in range(1, 1000):
            name = f"{stamp}-{n:03d}-{stem}"
            try:
                fd = os.open(self.dir / f"{name}.yaml", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                continue
            os.close(fd)
            write_profile(self.dir / f"{name}.yaml", profile, header=header)
            return name
        raise StoreError("bad_name", f"no free name for {stem!r} at {stamp}")

    def active(self) -> str | None:
        """The active name, or None (no choice made, or the file does not name a profile)."""
        try:  # a regular file of a line: a FIFO or a device put there is no choice either
            name = inputs.read_text(self.dir / ACTIVE, inputs.STORE_ACTIVE).strip()
        except inputs.InputError:
            return None
        return name if NAME_RE.fullmatch(name) else None

    def set_active(self, name: str) -> None:
        """Make ``name`` the active one, atomically and durably."""
        self.path(name)
        tmp = self.dir / f".{ACTIVE}.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(name + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.dir / ACTIVE)
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
