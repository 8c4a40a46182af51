"""The daemon's events: one fan-out to every listener (the bus, the run logger), and warnings
rate-limited per kind. Owns: the listener list (under its lock) and the limiter's counters."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

log = logging.getLogger("piezod")


class WarningLimiter:
    """At most one warning per kind per ``period_s``; the next one says how many were suppressed."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def admit(self, kind: str) -> int | None:
        """None: suppress this one; else how many were suppressed since the last admitted."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -math.inf) < self.period_s:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return None
            self._last[kind] = now
            return self._suppressed.pop(kind, 0)


class Events:
    """``publish(doc)`` logs the event and hands it to every listener; a listener's failure is
    logged and the others still get it. ``warn(kind, text)``: a warning event, at most one a
    second per kind, then a count of those suppressed."""

    def __init__(self, period_s: float = 1.0) -> None:
        self._listeners: list[Callable[[dict], None]] = []
        self._lock = threading.Lock()
        self.warnings = WarningLimiter(period_s)

    def listen(self, fn: Callable[[dict], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def publish(self, doc: dict) -> None:
        text = " ".join(f"{k}={v}" for k, v in doc.items() if v is not None and k != "seq")
        log.info("event %s", text)
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(doc)
            except Exception:  # noqa: BLE001 - a listener's failure must not stop the others
                log.exception("event listener failed")

    def warn(self, kind: str, text: str) -> None:
        suppressed = self.warnings.admit(kind)
        if suppressed is None:
            return
        if suppressed:
            text += f" ({suppressed} more like it suppressed in the last {self.warnings.period_s:g} s)"
        log.warning("%s", text)
        self.publish({"kind": "warning", "text": text, "suppressed": suppressed})
