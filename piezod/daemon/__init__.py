"""The daemon's process (``piezod``): a small ``Daemon`` composing one service per concern —
the loop's supervision, runs, calibration, the profile store, status and events
(docs/architecture.md#the-daemons-services)."""

from piezod.daemon.core import Daemon
from piezod.daemon.events import WarningLimiter
from piezod.daemon.lock import AxisLock, AxisLockError
from piezod.daemon.runs import APPROACH_MIN_NM, APPROACH_MIN_S, APPROACH_NM_PER_S

__all__ = ["APPROACH_MIN_NM", "APPROACH_MIN_S", "APPROACH_NM_PER_S", "AxisLock", "AxisLockError", "Daemon",
           "WarningLimiter"]
