"""The axis's setup and the profile store: which profile each axis runs, its limits and its
controller, as ONE immutable snapshot (:class:`AxisSetup`) that a profile swap replaces whole —
a reader takes ``service.setup`` once and sees one consistent profile, limits and controller,
never half of a swap. Also the model-drift check against the profile in use
(docs/daemon.md#model-drift) and the store's requests (docs/daemon.md#the-profile-store).

Owns: the store, the setup snapshot, the last model_drift (under ``_lock``).
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from piezod.bus.codec import RequestError
from piezod.config import DaemonConfig, axis_configs, profiles_dir
from piezod.daemon.events import Events
from piezod.errors import PiezodError
from piezod.model.profile import Profile, load_profile
from piezod.model.store import ProfileStore, StoreError
from piezod.runtime.engine import build_controller
from piezod.runtime.lockstep import trajectory_limits

log = logging.getLogger("piezod")


@dataclass(frozen=True)
class AxisSetup:
    """What the daemon runs, per axis of the stage (a single axis is a stage of one), frozen.
    ``profile``/``limits``/``controller`` are the first axis's (a single axis's own)."""

    cfg: DaemonConfig
    axis_cfgs: tuple[tuple[str, DaemonConfig], ...]
    profiles: dict[str, Profile]
    limits: dict[str, Any]  # piezod.runtime.lockstep.TrajectoryLimits per axis
    controllers: dict[str, dict]  # each axis's controller.describe()
    active_name: str | None = None  # the store's profile in use, if one is
    store_warning: str | None = None
    dt: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", 1.0 / self.cfg.rate_hz)

    @property
    def axes(self) -> list[str]:
        return [n for n, _ in self.axis_cfgs]

    @property
    def stage(self) -> bool:
        return len(self.axis_cfgs) > 1

    @property
    def profile(self) -> Profile:
        return self.profiles[self.axis_cfgs[0][0]]

    @property
    def primary_limits(self):
        return self.limits[self.axis_cfgs[0][0]]

    @property
    def controller_desc(self) -> dict:
        return self.controllers[self.axis_cfgs[0][0]]

    @classmethod
    def build(cls, cfg: DaemonConfig, active_name: str | None = None, store_warning: str | None = None,
              profiles: dict[str, Profile] | None = None) -> AxisSetup:
        """Load every axis's profile (unless given), derive its limits and controller. Raises
        PiezodError naming the axis (a stage) or the file."""
        dt = 1.0 / cfg.rate_hz
        acfgs = tuple(axis_configs(cfg))
        stage = len(acfgs) > 1
        if profiles is None:
            profiles = {}
            for name, acfg in acfgs:
                try:
                    profiles[name] = load_profile(acfg.profile)
                except PiezodError as exc:
                    if not stage:
                        raise
                    raise type(exc)(f"axes.{name}.profile: {exc}") from None
        limits = {name: trajectory_limits(profiles[name], dt, acfg.safety.slew_v_per_s,
                                          acfg.safety.position_limits_nm) for name, acfg in acfgs}
        controllers = {name: build_controller(acfg, profiles[name], dt).describe() for name, acfg in acfgs}
        return cls(cfg, acfgs, profiles, limits, controllers, active_name, store_warning)


class ProfileService:
    """The profile store and the setup snapshot. ``use(name, exclusive, restart)`` swaps the
    profile: ``exclusive(prefix)`` is the run service's "idle, and no run accepted meanwhile"
    context; ``restart(new_cfg, old_cfg)`` restarts the loop on the new configuration (the loop
    service's ``restart_with``)."""

    def __init__(self, cfg: DaemonConfig, events: Events) -> None:
        self.events = events
        self.store = ProfileStore(profiles_dir(cfg))
        warning = None
        active = self.store.active()
        if active is not None:  # the store's choice (piezoctl profile use) outlives a restart
            try:
                self.store.usable(active)
                cfg = cfg.model_copy(update={"profile": str(self.store.path(active))})
            except StoreError as exc:
                warning = (f"the store's active profile {active!r} cannot be used ({exc.message}); "
                           f"running the configured {cfg.profile!r}")
                log.error("%s", warning)
        self.setup = AxisSetup.build(cfg, active if warning is None else None, warning)
        self._lock = threading.Lock()
        self._drift: dict | None = None  # the last model_drift, until another profile is used

    @property
    def model_drift(self) -> dict | None:
        with self._lock:
            return None if self._drift is None else dict(self._drift)

    # -- the store's requests ------------------------------------------------------------------
    def request(self, op: str, name: str | None, exclusive: Callable, restart: Callable) -> dict:
        """list | show NAME | use NAME."""
        s = self.setup
        if op == "use" and s.stage:
            raise RequestError("not_applicable", f"profile use refused: stage {s.cfg.axis} has {len(s.axes)} "
                               "axes, each with its profile in the configuration (axes.<name>.profile)", "op")
        if op == "list":
            return {"ok": True, "dir": str(self.store.dir), "active": s.active_name, "running": s.profile.name,
                    "profiles": [p.as_dict() for p in self.store.list()]}
        try:
            if op == "show":
                return {"ok": True, "name": name, "profile": self.store.mapping(str(name))}
            return self.use(str(name), exclusive, restart)
        except StoreError as exc:
            raise RequestError(exc.code, exc.message, "name") from None

    def use(self, name: str, exclusive: Callable, restart: Callable) -> dict:
        """Make the stored profile ``name`` the axis's: refused unless idle; it must load and pass
        the check; the loop restarts on it (the output safe meanwhile); the choice is written to
        the store, so a restart of the daemon keeps it."""
        with exclusive("profile use refused: "):
            old = self.setup
            profile = self.store.usable(name)
            path = self.store.path(name)
            new_cfg = old.cfg.model_copy(update={"profile": str(path)})
            try:
                new = AxisSetup.build(new_cfg, name, None, profiles={old.axes[0]: profile})
            except (PiezodError, ValueError) as exc:
                raise RequestError("bad_profile", f"{path}: {exc}", "name") from None
            restart(new_cfg, old.cfg)
            self.setup = new
            self.store.set_active(name)
            with self._lock:
                self._drift = None
        self.events.publish({"kind": "profile", "run_id": None, "from": old.profile.name, "to": profile.name,
                             "name": name, "text": f"profile {name} ({profile.name}) in use; the loop restarted on it"})
        log.info("profile %s (%s) in use", name, profile.name)
        return {"ok": True, "name": name, "profile": profile.name}

    # -- model drift ---------------------------------------------------------------------------
    def model_watch(self):
        """A new run's model-error watch: FL's observer on a profile without a mode, else None."""
        from piezod.control.metrics import SETTLE_S
        from piezod.runlog.drift import Watch

        s = self.setup
        if s.cfg.controller.kind != "fl" or s.profile.dynamics.modes:
            return None
        return Watch(s.profile, s.dt, SETTLE_S)

    def check_drift(self, run_id: str, metrics: dict) -> None:
        """After a run: its model error against factor × the profile's fit RMSE [nm]."""
        s = self.setup
        fit_doc = (s.profile.provenance or {}).get("fit") or {}
        fit = fit_doc.get("rmse_nm")
        model = metrics.get("model_rms_nm")
        if model is None or not (isinstance(fit, int | float) and math.isfinite(fit) and fit > 0):
            return
        limit = s.cfg.drift.factor * fit
        if model <= limit:
            return
        drift = {"run_id": run_id, "model_rms_nm": model, "fit_rmse_nm": fit, "ratio": model / fit,
                 "limit_nm": limit, "profile": s.profile.name}
        with self._lock:
            self._drift = drift
        text = (f"run {run_id}: the model error is {model:.3g} nm rms, {model / fit:.2g} x the profile's fit "
                f"({fit:.3g} nm; limit {s.cfg.drift.factor:g} x): the actuator has drifted from profile "
                f"{s.profile.name}; recalibrate")
        log.warning("%s", text)
        self.events.publish({"kind": "model_drift", **drift, "text": text})
