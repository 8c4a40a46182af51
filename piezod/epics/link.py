"""The daemon side of one axis in the IOC: a piezod.client session, the newest telemetry sample,
the events, and a status poll — what the PVs are made of (piezod/epics/ioc.py). Nothing here
knows EPICS."""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass

from piezod.bus import telemetry
from piezod.client import Client, ClientError

log = logging.getLogger("piezod.epics")


@dataclass(frozen=True)
class Sample:
    """The newest tick of a telemetry batch."""

    unix_s: float  # the tick's time as unix time (batch t0_unix + t_s)
    position_nm: float
    setpoint_nm: float
    voltage_v: float
    state: int  # piezod.epics.moves.STATES index
    received_at: float  # monotonic [s], when the batch arrived


class AxisLink:
    """One daemon's axis, seen through piezod.client: ``sample`` (the newest telemetry tick),
    ``status`` (the newest status document), ``events`` (a queue of the daemon's events) and
    ``answering(now)``: whether the daemon is heard from."""

    def __init__(self, axis: str, connect: list[str] | None, config_file: str | None, timeout_s: float = 2.0,
                 comm_timeout_s: float = 1.0, status_period_s: float = 1.0) -> None:
        self.axis = axis
        self.comm_timeout_s = comm_timeout_s
        self.status_period_s = status_period_s
        self.client = Client(axis, connect=connect, config_file=config_file, timeout_s=timeout_s)
        self.events: queue.Queue[dict] = queue.Queue()
        self._lock = threading.Lock()
        self._sample: Sample | None = None
        self._status: dict | None = None
        self._status_at = -math.inf  # monotonic time of the last status answer
        self._status_failed = True  # the last status query got no answer
        self.unsupported: str | None = None  # why this daemon's axis cannot be served (a stage), once known
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name=f"status-{axis}", daemon=True)

    def start(self) -> None:
        self.client.on_telemetry(self._on_batch)
        self.client.on_events(self.events.put)
        self._poller.start()

    def close(self) -> None:
        self._stop.set()
        self._poller.join(timeout=5)
        self.client.close()

    # -- what arrives ---------------------------------------------------------------------------
    def _on_batch(self, b: telemetry.TelemetryBatch) -> None:
        if not b.n:
            return
        cols = b.columns
        s = Sample(unix_s=b.t0_unix + float(cols["t_s"][-1]), position_nm=float(cols["position_nm"][-1]),
                   setpoint_nm=float(cols["setpoint_nm"][-1]), voltage_v=float(cols["voltage_v"][-1]),
                   state=int(cols["state"][-1]), received_at=time.monotonic())
        with self._lock:
            self._sample = s

    def _poll(self) -> None:
        """Status every status_period_s; four times as often while the daemon does not answer, so
        a restarted daemon is seen soon."""
        while not self._stop.is_set():
            try:
                st = self.client.status()
            except ClientError as exc:
                with self._lock:
                    if not self._status_failed:
                        log.warning("%s: status not answered: %s", self.axis, exc)
                    self._status_failed = True
            else:
                axes = st.get("axes")
                names = sorted(axes) if isinstance(axes, dict) else []
                with self._lock:
                    self._status, self._status_at, self._status_failed = st, time.monotonic(), False
                    if len(names) > 1 and self.unsupported is None:
                        # one telemetry stream of several axes: the PVs would show the first
                        # axis's readback as this axis's, and a move needs a stage path
                        self.unsupported = (f"unsupported: {self.axis} is a stage of {len(names)} axes "
                                            f"({', '.join(names)}); piezod-ioc serves single-axis "
                                            "daemons (docs/epics.md)")
                        log.error("%s", self.unsupported)
            with self._lock:
                failed = self._status_failed
            self._stop.wait(self.status_period_s / 4 if failed else self.status_period_s)

    # -- what the PVs read ----------------------------------------------------------------------
    @property
    def sample(self) -> Sample | None:
        with self._lock:
            return self._sample

    @property
    def status(self) -> dict | None:
        with self._lock:
            return self._status

    def answering(self, now: float) -> bool:
        """The daemon is heard from: a telemetry batch within comm_timeout_s (the daemon publishes
        one every 20 ms) and its last status query answered."""
        with self._lock:
            s, failed = self._sample, self._status_failed
            if self.unsupported is not None:
                return False  # never shown as live: its PVs stay INVALID, FAULT says why
        return s is not None and not failed and now - s.received_at <= self.comm_timeout_s

    def limits_nm(self) -> tuple[float, float] | None:
        """The daemon's position envelope (status ``limits.position_nm``), or None while unknown."""
        st = self.status
        lim = ((st or {}).get("limits") or {}).get("position_nm")
        if isinstance(lim, list) and len(lim) == 2 and all(isinstance(v, int | float) for v in lim):
            return float(lim[0]), float(lim[1])
        return None
