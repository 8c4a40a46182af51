"""The daemon ↔ loop link: the only module that knows the shared-memory layout.

Two processes share four blocks (docs/architecture.md, "The loop link"):

* ``header``: named float64 fields (``FIELDS``), then ``AXIS_FIELDS`` once per axis of the stage,
  each with ONE writer — the loop (``L``) or the daemon (``D``). Nothing else in piezod touches a
  slot; the roles below are the API.
* ``samples``: the per-tick ring (``piezod.runtime.ring``), one row per axis per tick, written by
  the loop, published by ``sample_seq`` once every axis of the tick is written.
* ``events``: a ring of fixed event records [seq, t_s, kind, from, to, cause, run, fault, unix_s,
  arg, axis], written by the loop, published by ``event_seq``.
* ``refs``: the reference arena, for each axis two halves of ``MAX_REF_SAMPLES`` float64, written
  by the daemon. Both processes map the whole arena when the loop starts (sparse: tmpfs gives a page
  only when it is written), so a run costs the loop no mmap: the daemon writes the trajectory
  into the half the last run did not use and the command names the half and the length.

Publication protocol. A writer writes the data, then bumps the sequence number that announces
it; a reader reads the number, then the data. The status fields the daemon reads together
(state, fault, run, voltage…) are written under a seqlock: ``status_seq`` odd while the loop
writes them, even when done; the reader retries until it sees the same even number before and
after its copy.

Memory order. Each field access is one 8-byte aligned load or store made by a C call of CPython
(memoryview item access), which the interpreter executes in program order. On x86-64 (TSO) the
hardware keeps stores in order with stores and loads with loads, so "data, then sequence
number" is seen in that order by the other core and the seqlock is correct. A weakly ordered CPU
(aarch64, POWER) may reorder both; Python offers no fence, so ``check_platform`` refuses to start
there with a clear message rather than run a link whose correctness is unproven.

Commands. One command record (``cmd_*`` fields, written by the daemon) and a claim token (a
process-shared semaphore). The daemon writes the record, releases the token, bumps ``cmd_seq``;
the loop, seeing a new ``cmd_seq``, takes the token without waiting (``sem_trywait``) and only
then reads the record, executes it and writes ``ack_seq``/``ack_result``. A daemon that gives up
waiting takes the token back itself: whoever holds the token decides, so a command answered
"timeout" has been cancelled and never executes later. Emergency stop has its own counter
(``estop_seq``), checked first on every tick, behind nothing.
"""

from __future__ import annotations

import mmap
import os
import platform
import time
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from piezod.errors import PiezodError
from piezod.runtime.ring import N_COLUMNS, SampleRing
from piezod.runtime.states import Command, Refusal

# name, writer ("L" loop, "D" daemon)
FIELDS = (
    ("ready", "L"),  # 0 starting, 1 looping, -1 failed to start
    ("pid", "L"),  # the loop process's pid
    ("volt_lo_v", "L"),  # the output's allowed range [V]: the driver's and the profile's, intersected
    ("volt_hi_v", "L"),
    ("t0_unix", "L"),  # unix time of the clock's t = 0 [s]
    ("heartbeat", "L"),  # ticks executed (also when nothing else changes)
    ("status_seq", "L"),  # seqlock over the status fields below
    ("state", "L"),  # piezod.runtime.states.State
    ("fault", "L"),  # piezod.runtime.states.Fault
    ("run", "L"),  # run number in progress (0: none)
    ("run_i", "L"),  # its tick index
    ("run_n", "L"),  # its last tick index
    ("armed", "L"),  # run number accepted and waiting for its start tick (0: none)
    ("voltage_v", "L"),  # the output last applied [V]
    ("position_nm", "L"),  # the last reading [nm]
    ("setpoint_nm", "L"),  # the tick's reference [nm]
    ("t_s", "L"),  # the tick's time [s]
    ("missed", "L"),  # deadlines missed
    ("late_max_us", "L"),  # worst lateness [µs]
    ("sample_seq", "L"),  # samples published in the ring
    ("event_seq", "L"),  # events published in the event ring
    ("ack_seq", "L"),  # the last command record executed or refused
    ("ack_result", "L"),  # its piezod.runtime.states.Refusal
    ("estop_ack", "L"),  # the last estop_seq acted on
    ("exited", "L"),  # 1 once the loop has closed the driver
    ("fault_axis", "L"),  # which axis the fault is on: its index + 1 (0: the stage as a whole, or none)
    ("missed_overrun", "L"),  # missed deadlines by class (piezod.runtime.clock): the tick's own work overran
    ("missed_late_wake", "L"),  # … the loop was preempted or woke late
    ("missed_host_stall", "L"),  # … the host stalled (more than clock.STALL_PERIODS at once, no overrun)
    ("gc_runs", "L"),  # collections of Python's garbage collector in the loop process (it is disabled there: 0)
    ("cmd_seq", "D"),  # command records posted
    ("cmd_kind", "D"),  # piezod.runtime.states.Command
    ("cmd_run", "D"),  # RUN: the run number
    ("cmd_ref_half", "D"),  # RUN: which half of the reference arena
    ("cmd_ref_n", "D"),  # RUN: how many samples
    ("cmd_start_at", "D"),  # RUN: the common start time [unix s] (NaN: the next tick)
    ("cmd_playback", "D"),  # RUN: 1 when the reference is a voltage path played open loop (calibration)
    ("sp_seq", "D"),  # setpoints posted (the loop applies the newest; older ones are gone)
    ("estop_seq", "D"),  # emergency stops requested
)
INDEX = {name: i for i, (name, _) in enumerate(FIELDS)}
WRITER = dict(FIELDS)
N_FIELDS = len(FIELDS)
# per axis, after FIELDS: axis a's field j at N_FIELDS + a * N_AXIS_FIELDS + j (the scalar
# voltage_v, position_nm, setpoint_nm above are axis 0's, kept for single-axis readers)
AXIS_FIELDS = (
    ("voltage_v", "L"),  # the output last applied [V]
    ("position_nm", "L"),  # the last reading [nm]
    ("setpoint_nm", "L"),  # the tick's reference [nm]
    ("sp_nm", "D"),  # the newest streamed setpoint [nm]
)
N_AXIS_FIELDS = len(AXIS_FIELDS)
AXIS_INDEX = {name: j for j, (name, _) in enumerate(AXIS_FIELDS)}
STATUS_FIELDS = ("state", "fault", "run", "run_i", "run_n", "armed", "voltage_v", "position_nm", "setpoint_nm",
                 "t_s", "missed", "late_max_us", "heartbeat", "fault_axis")
EVENT_FIELDS = 11
EVENT_CAPACITY = 4096
MAX_REF_SAMPLES = 50_000_001  # piezod.control.trajectory.MAX_SAMPLES + the extra sample for the last rate
_X86 = {"x86_64", "amd64", "i386", "i686", "x86"}


class LinkError(PiezodError, RuntimeError):
    """The link cannot be used on this machine or with these blocks."""


def check_platform(machine: str | None = None) -> None:
    """Refuse a CPU whose memory order the link's protocol does not hold on (module docstring)."""
    m = (machine or platform.machine()).lower()
    if m not in _X86:
        raise LinkError(f"piezod's loop link relies on x86-64 store/load ordering; this CPU is {m!r} (weakly "
                        "ordered), where the shared-memory protocol is not proven: piezod refuses to start here. "
                        "See docs/architecture.md, 'Memory order'.")


@dataclass(frozen=True)
class LinkNames:
    """What the loop process needs to attach: block names and the ring's capacity."""

    header: str
    samples: str
    events: str
    refs: str
    capacity: int
    n_axes: int = 1


@dataclass(frozen=True)
class CommandRecord:
    kind: Command
    run: int = 0
    ref_half: int = 0
    ref_n: int = 0
    start_at: float = float("nan")
    playback: bool = False  # RUN: the reference holds voltages [V], applied open loop (calibration)


@dataclass(frozen=True)
class Status:
    """A consistent copy of the loop's status fields (one seqlock read)."""

    state: int
    fault: int
    run: int
    run_i: int
    run_n: int
    armed: int
    voltage_v: float
    position_nm: float
    setpoint_nm: float
    t_s: float
    missed: int
    late_max_us: float
    heartbeat: int
    fault_axis: int = 0  # the faulted axis's index + 1 (0: the stage as a whole, or no fault)
    axes: tuple[tuple[float, float, float], ...] = ()  # per axis: (voltage_v, position_nm, setpoint_nm)


def _buf(shm: shared_memory.SharedMemory) -> memoryview:
    """An open block's buffer (``SharedMemory.buf`` is None only once the block is closed)."""
    buf = shm.buf
    if buf is None:
        raise LinkError(f"shared-memory block {shm.name} is closed")
    return buf


class _Blocks:
    """The four blocks, created by the daemon (``owner``) or attached by the loop, or plain memory
    for an in-process engine (tests, lockstep)."""

    def __init__(self, capacity: int, names: LinkNames | None = None, create: bool = False,
                 ref_samples: int = MAX_REF_SAMPLES, n_axes: int = 1) -> None:
        self.capacity = int(capacity)
        self.ref_samples = int(ref_samples)
        self.n_axes = int(names.n_axes if names is not None else n_axes)
        self.n_header = N_FIELDS + self.n_axes * N_AXIS_FIELDS
        sizes = (self.n_header * 8, self.capacity * self.n_axes * N_COLUMNS * 8, EVENT_CAPACITY * EVENT_FIELDS * 8,
                 self.n_axes * 2 * self.ref_samples * 8)
        self._shms: list[shared_memory.SharedMemory] = []
        self._maps: list[mmap.mmap] = []
        self.owner = create
        bufs: list[bytearray | memoryview | mmap.mmap]
        if create:
            self._shms = [shared_memory.SharedMemory(create=True, size=n) for n in sizes]
            bufs = [_buf(s) for s in self._shms]
        elif names is None:  # in-process
            self._maps.append(mmap.mmap(-1, sizes[3]))
            bufs = [*(bytearray(n) for n in sizes[:3]), self._maps[-1]]
        else:
            self._shms = [shared_memory.SharedMemory(name=n) for n in (names.header, names.samples, names.events)]
            bufs = [_buf(s) for s in self._shms]
            fd = os.open(f"/dev/shm/{names.refs.lstrip('/')}", os.O_RDWR)
            try:
                self._maps.append(mmap.mmap(fd, sizes[3]))
            finally:
                os.close(fd)
            bufs.append(self._maps[-1])
        self.h = memoryview(bufs[0]).cast("B").cast("d")
        self.header = np.ndarray((self.n_header,), dtype=np.float64, buffer=bufs[0])
        self.ring = SampleRing(self.capacity, buffer=bufs[1], n_axes=self.n_axes)
        self.events = np.ndarray((EVENT_CAPACITY, EVENT_FIELDS), dtype=np.float64, buffer=bufs[2])
        self.refs = np.ndarray((self.n_axes, 2, self.ref_samples), dtype=np.float64, buffer=bufs[3])
        if create or names is None:
            self.header[:] = 0.0

    @property
    def names(self) -> LinkNames:
        h, s, e, r = (x.name for x in self._shms)
        return LinkNames(h, s, e, r, self.capacity, self.n_axes)

    def close(self) -> None:
        self.h.release()
        del self.ring.block, self.ring.ticks  # the roles share this ring: no view of the buffer may remain
        del self.header, self.events, self.refs, self.ring
        for m in self._maps:
            try:
                m.close()
            except BufferError:
                pass
        for shm in self._shms:
            try:
                shm.close()
            except BufferError:
                pass
            if self.owner:
                try:
                    shm.unlink()
                except FileNotFoundError:
                    pass


class LoopSide:
    """The loop process's role: publishes its status, samples and events; takes commands,
    setpoints and emergency stops. Every method is allocation-free on the steady path."""

    def __init__(self, blocks: _Blocks, token) -> None:
        self.b = blocks
        self.h = blocks.h
        self.ring = blocks.ring
        self.token = token
        self._cmd_seen = 0.0
        self._sp_seen = 0.0
        self._estop_seen = 0.0
        self._event_seq = 0
        self._gc_runs = 0.0
        i = INDEX
        self._i_cmd, self._i_sp, self._i_estop = i["cmd_seq"], i["sp_seq"], i["estop_seq"]
        self._i_hb, self._i_ss, self._i_sample = i["heartbeat"], i["status_seq"], i["sample_seq"]
        self._i = tuple(i[n] for n in ("state", "fault", "run", "run_i", "run_n", "armed", "voltage_v",
                                       "position_nm", "setpoint_nm", "t_s", "missed", "late_max_us", "fault_axis"))
        # publish_stage's compiled call writes state … late_max_us as one run of fields
        assert self._i[:12] == tuple(range(self._i[0], self._i[0] + 12)), "FIELDS: state … late_max_us in order"
        self._layout = np.array([self._i[0], self._i[12], N_FIELDS, N_AXIS_FIELDS, int(blocks.n_axes > 1)],
                                dtype=np.int64)
        self.n_axes = blocks.n_axes
        self._many = self.n_axes > 1
        self._axis0 = N_FIELDS
        self._i_sp_axis = tuple(N_FIELDS + a * N_AXIS_FIELDS + AXIS_INDEX["sp_nm"] for a in range(self.n_axes))

    def set(self, name: str, value: float) -> None:
        """Set-up and exit fields (ready, pid, t0_unix, exited), and the missed-deadline counters by
        class (written only by a tick that found deadlines gone): not on the steady tick path."""
        if WRITER[name] != "L":
            raise LinkError(f"link field {name!r} is written by the daemon, not the loop")
        self.h[INDEX[name]] = value

    def count_gc(self) -> None:
        """One more collection of Python's garbage collector in the loop process (``gc_runs``, read
        as status ``loop.gc_runs``). The loop is the field's one writer: it keeps the count itself."""
        self._gc_runs += 1.0
        self.h[INDEX["gc_runs"]] = self._gc_runs

    # -- per tick ------------------------------------------------------------------------------
    def estop_requested(self) -> bool:
        return self.h[self._i_estop] != self._estop_seen

    def ack_estop(self) -> None:
        self._estop_seen = self.h[self._i_estop]
        self.h[INDEX["estop_ack"]] = self._estop_seen

    def command_posted(self) -> bool:
        return self.h[self._i_cmd] != self._cmd_seen

    def take_command(self) -> CommandRecord | None:
        """The posted command if the loop wins its token (else it was cancelled: None)."""
        self._cmd_seen = self.h[self._i_cmd]
        if not self.token.acquire(False):
            return None
        h, i = self.h, INDEX
        return CommandRecord(Command(int(h[i["cmd_kind"]])), int(h[i["cmd_run"]]), int(h[i["cmd_ref_half"]]),
                             int(h[i["cmd_ref_n"]]), h[i["cmd_start_at"]], h[i["cmd_playback"]] == 1.0)

    def ack_command(self, result: Refusal) -> None:
        self.h[INDEX["ack_result"]] = int(result)
        self.h[INDEX["ack_seq"]] = self._cmd_seen

    @property
    def reference_arena(self) -> np.ndarray:
        """Every axis's two reference halves, shape (axes, 2, capacity): what ``reference`` views."""
        return self.b.refs

    def reference(self, half: int, n: int, axis: int = 0) -> np.ndarray:
        """An axis's reference of the run: a view of the arena the daemon filled before posting (no mmap)."""
        return self.b.refs[axis, half, :n]

    def new_setpoint(self) -> float | None:
        """Axis 0's newest streamed setpoint [nm] if setpoints came since the last call, else None
        (then ``setpoint(a)`` has every axis's newest)."""
        seq = self.h[self._i_sp]
        if seq == self._sp_seen:
            return None
        self._sp_seen = seq
        return self.h[self._i_sp_axis[0]]

    def setpoint(self, axis: int) -> float:
        """Axis ``axis``'s newest streamed setpoint [nm]."""
        return self.h[self._i_sp_axis[axis]]

    def skip_setpoints(self) -> None:
        """Forget setpoints posted before now (a stream starts from the next one)."""
        self._sp_seen = self.h[self._i_sp]

    def publish(self, state, fault, run, run_i, run_n, armed, voltage_v, position_nm, setpoint_nm, t_s, missed,
                late_max_us, heartbeat, sample_seq, fault_axis=0, cores=()) -> None:
        """One tick's status under the seqlock, then the sample count and the heartbeat. cores: the
        stage's loop cores in axis order (each axis's x_v, driver.position_nm, setpoint_nm)."""
        h = self.h
        ss = self._i_ss
        h[ss] = h[ss] + 1.0  # odd: writing
        i = self._i
        h[i[0]] = state
        h[i[1]] = fault
        h[i[2]] = run
        h[i[3]] = run_i
        h[i[4]] = run_n
        h[i[5]] = armed
        h[i[6]] = voltage_v
        h[i[7]] = position_nm
        h[i[8]] = setpoint_nm
        h[i[9]] = t_s
        h[i[10]] = missed
        h[i[11]] = late_max_us
        h[i[12]] = fault_axis
        if self._many:  # a single axis's are the scalar fields above (the reader takes them from there)
            j = self._axis0
            a, n = 0, self.n_axes
            while a < n:  # small ints, no iterator object: nothing allocated per tick
                c = cores[a]
                h[j] = c.x_v
                h[j + 1] = c.driver.position_nm
                h[j + 2] = c.setpoint_nm
                j += N_AXIS_FIELDS
                a += 1
        h[self._i_hb] = heartbeat
        h[ss] = h[ss] + 1.0  # even: done
        h[self._i_sample] = sample_seq

    def publish_stage(self, stage, state, run, armed, t_s, missed, late_max_us, heartbeat, sample_seq,
                      fault_axis, finish_seq=-1.0, compute_us=0.0) -> None:
        """``publish`` for a compiled stage (piezod.runtime.compiled): its status fields — the fault,
        the run's index, each axis's voltage, position and setpoint — written by one compiled call
        from the stage's state, inside the same seqlock. finish_seq ≥ 0: the same call first writes
        compute_us into that tick's rows (``ring.finish_tick``), which sample_seq then publishes."""
        h = self.h
        ss = self._i_ss
        h[ss] = h[ss] + 1.0  # odd: writing
        stage.publish(self.b.header, self._layout, state, run, armed, t_s, missed, late_max_us, fault_axis, finish_seq,
                      compute_us)
        h[self._i_hb] = heartbeat
        h[ss] = h[ss] + 1.0  # even: done
        h[self._i_sample] = sample_seq

    def emit(self, t_s: float, kind: int, frm: int = 0, to: int = 0, cause: int = 0, run: int = 0, fault: int = 0,
             unix_s: float = 0.0, arg: float = 0.0, axis: int = 0) -> None:
        """Append an event record and publish it."""
        ev = self.b.events
        row = self._event_seq % EVENT_CAPACITY
        self._event_seq += 1
        ev[row, 0] = self._event_seq
        ev[row, 1] = t_s
        ev[row, 2] = kind
        ev[row, 3] = frm
        ev[row, 4] = to
        ev[row, 5] = cause
        ev[row, 6] = run
        ev[row, 7] = fault
        ev[row, 8] = unix_s
        ev[row, 9] = arg
        ev[row, 10] = axis
        self.h[INDEX["event_seq"]] = self._event_seq


class DaemonSide:
    """The daemon's role: posts commands, setpoints and emergency stops; reads status, samples
    and events. Thread-safe where it says so; the link holds no lock the loop could wait on."""

    def __init__(self, blocks: _Blocks, token) -> None:
        self.b = blocks
        self.h = blocks.h
        self.ring = blocks.ring
        self.token = token
        self.capacity = blocks.capacity
        self._cmd_seq = 0
        self._estop_seq = 0
        self._next_half = 0
        self._event_seen = 0
        self.n_axes = blocks.n_axes

    def get(self, name: str) -> float:
        return self.h[INDEX[name]]

    def status(self) -> Status:
        """A consistent snapshot of the status fields (seqlock read; retries while the loop writes)."""
        h, ss = self.h, INDEX["status_seq"]
        idx = [INDEX[n] for n in STATUS_FIELDS] + [N_FIELDS + a * N_AXIS_FIELDS + j for a in range(self.n_axes)
                                                   for j in range(3)]
        for _ in range(10_000):
            s1 = h[ss]
            if s1 % 2 == 0:
                vals = [h[i] for i in idx]
                if h[ss] == s1:
                    break
        else:  # the loop died mid-write: what is there is the best there is
            vals = [h[i] for i in idx]
        v = dict(zip(STATUS_FIELDS, vals[:len(STATUS_FIELDS)], strict=True))
        per = vals[len(STATUS_FIELDS):]
        axes: tuple[tuple[float, float, float], ...]
        if self.n_axes == 1:  # the loop publishes a single axis in the scalar fields only
            axes = ((v["voltage_v"], v["position_nm"], v["setpoint_nm"]),)
        else:
            axes = tuple((per[a * 3], per[a * 3 + 1], per[a * 3 + 2]) for a in range(self.n_axes))
        return Status(int(v["state"]), int(v["fault"]), int(v["run"]), int(v["run_i"]), int(v["run_n"]),
                      int(v["armed"]), v["voltage_v"], v["position_nm"], v["setpoint_nm"], v["t_s"], int(v["missed"]),
                      v["late_max_us"], int(v["heartbeat"]), int(v["fault_axis"]), axes)

    # -- commands (the caller serializes them; the daemon holds its command lock) --------------
    def write_reference(self, ref_nm: np.ndarray, axis: int = 0) -> int:
        """Copy an axis's reference of a run into the free half of its arena; returns the half (the
        same for every axis until the run is posted)."""
        n = ref_nm.size
        if n > self.b.ref_samples:
            raise LinkError(f"a reference of {n} samples exceeds the arena's {self.b.ref_samples}")
        half = self._next_half
        self.b.refs[axis, half, :n] = ref_nm
        return half

    def post(self, rec: CommandRecord) -> int:
        """Write the record, release its token, announce it. Returns its sequence number."""
        h, i = self.h, INDEX
        h[i["cmd_kind"]] = int(rec.kind)
        h[i["cmd_run"]] = rec.run
        h[i["cmd_ref_half"]] = rec.ref_half
        h[i["cmd_ref_n"]] = rec.ref_n
        h[i["cmd_start_at"]] = rec.start_at
        h[i["cmd_playback"]] = 1.0 if rec.playback else 0.0
        self._cmd_seq += 1
        self.token.release()
        h[i["cmd_seq"]] = self._cmd_seq
        if rec.kind is Command.RUN:
            self._next_half = 1 - rec.ref_half
        return self._cmd_seq

    def answered(self, seq: int) -> Refusal | None:
        """The loop's verdict on command ``seq``, or None while it has not answered."""
        if self.h[INDEX["ack_seq"]] >= seq:
            return Refusal(int(self.h[INDEX["ack_result"]]))
        return None

    def cancel(self) -> bool:
        """Take the posted command's token back: True if it is cancelled (the loop never took it,
        and now never will), False if the loop has it (it executes, or executed)."""
        return self.token.acquire(False)

    def wait_answer(self, seq: int, timeout_s: float, alive=lambda: True) -> Refusal | None:
        """Wait up to timeout_s for the verdict on ``seq``; None on timeout or a dead loop."""
        deadline = time.monotonic() + timeout_s
        while (res := self.answered(seq)) is None:
            if time.monotonic() > deadline or not alive():
                return None
            time.sleep(0.0001)
        return res

    def estop(self) -> int:
        """Request an emergency stop (lock-free, callable from any thread); returns its number."""
        self._estop_seq += 1
        self.h[INDEX["estop_seq"]] = self._estop_seq
        return self._estop_seq

    def estop_acked(self, n: int) -> bool:
        return self.h[INDEX["estop_ack"]] >= n

    def put_setpoint(self, position_nm) -> None:
        """Post the newest setpoint [nm]: a float (axis 0) or one value per axis (None: that axis
        keeps its last). The loop coalesces: it applies the newest it sees."""
        values = [position_nm] if isinstance(position_nm, int | float) else list(position_nm)
        for a, v in enumerate(values):
            if v is not None:
                self.h[N_FIELDS + a * N_AXIS_FIELDS + AXIS_INDEX["sp_nm"]] = v
        self.h[INDEX["sp_seq"]] = self.h[INDEX["sp_seq"]] + 1.0

    # -- samples and events ------------------------------------------------------------------
    def sample_seq(self) -> int:
        return int(self.h[INDEX["sample_seq"]])

    def rows(self, start: int, end: int, axis: int = 0) -> np.ndarray:
        """Copies of one axis's ring samples of ticks [start, end) (shape (end − start, N_COLUMNS))."""
        return self.ring.ticks[np.arange(start, end) % self.capacity, axis]

    def ticks(self, start: int, end: int) -> np.ndarray:
        """Copies of every axis's samples of ticks [start, end) (shape (end − start, n_axes, N_COLUMNS))."""
        return self.ring.ticks[np.arange(start, end) % self.capacity]

    @property
    def t0_unix(self) -> float:
        return self.h[INDEX["t0_unix"]]

    def new_events(self) -> list[np.ndarray]:
        """Event records published since the last call (oldest first; a burst beyond the ring's
        capacity keeps the newest EVENT_CAPACITY)."""
        seq = int(self.h[INDEX["event_seq"]])
        out = []
        if seq - self._event_seen > EVENT_CAPACITY:
            self._event_seen = seq - EVENT_CAPACITY
        while self._event_seen < seq:
            out.append(self.b.events[self._event_seen % EVENT_CAPACITY].copy())
            self._event_seen += 1
        return out


class Link:
    """Creates the blocks and the token, hands out the two roles."""

    def __init__(self, capacity: int, ctx=None, in_process: bool = False,
                 ref_samples: int = MAX_REF_SAMPLES, n_axes: int = 1) -> None:
        import multiprocessing as mp

        if not in_process:  # one process, one thread (tests, lockstep): program order is all it needs
            check_platform()
        ctx = ctx or mp.get_context("spawn")
        self.token = ctx.Semaphore(0)
        self.blocks = _Blocks(capacity, create=not in_process, ref_samples=ref_samples, n_axes=n_axes)
        self.daemon = DaemonSide(self.blocks, self.token)
        self._loop = LoopSide(self.blocks, self.token) if in_process else None

    @property
    def names(self) -> LinkNames:
        return self.blocks.names

    def loop_side(self) -> LoopSide:
        """The loop's role in this process (in-process engines: tests, lockstep)."""
        if self._loop is None:
            self._loop = LoopSide(self.blocks, self.token)
        return self._loop

    def close(self) -> None:
        self.blocks.close()


def attach(names: LinkNames, token) -> tuple[LoopSide, _Blocks]:
    """The loop process's side of a daemon's link."""
    check_platform()
    blocks = _Blocks(names.capacity, names=names)
    return LoopSide(blocks, token), blocks
