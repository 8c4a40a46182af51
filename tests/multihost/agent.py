"""A client process on a lab host: it takes one JSON request a line on stdin, answers one JSON line
on stdout. The test drives it (``Agent`` in conftest.py) the way a person at that host would use
piezod.client — each named session is a Client opened from a Zenoh config file.

Requests: {"op": …, "session": NAME, …}; answers {"ok": true, "result": …} or {"ok": false,
"error": TEXT, "code": CODE}. Ops: open, close, status, request, run, cmd, subscribe, telemetry,
slow_subscribe, watch_alive, alive_events, raw_get, ping."""

from __future__ import annotations

import json
import sys
import threading
import time

from piezod.client import Client, ClientError


class Telemetry:
    """Every batch a session received: its seq range, lost flag and arrival time (monotonic s)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.batches: list[tuple[int, int, bool, float]] = []
        self.running = 0  # samples with the state "running" (1): the ticks of runs

    def add(self, b) -> None:
        with self.lock:
            self.batches.append((b.first_seq, b.n, bool(b.lost), time.monotonic()))
            self.running += int((b["state"] == 1).sum())

    def summary(self, since: float | None) -> dict:
        """Gaps in the sequence (samples the stream says are missing), the longest silence, counts."""
        with self.lock:
            batches = [x for x in self.batches if since is None or x[3] >= since]
        batches.sort(key=lambda x: x[0])
        gaps, lost_flags, dup = [], 0, 0
        for (s0, n0, _, _), (s1, _, lost, _) in zip(batches, batches[1:], strict=False):
            if s1 > s0 + n0:
                gaps.append({"after_seq": s0 + n0 - 1, "missing": s1 - (s0 + n0)})
            elif s1 < s0 + n0:
                dup += 1
            lost_flags += bool(lost)
        arrivals = sorted(x[3] for x in batches)
        silence = max((b - a for a, b in zip(arrivals, arrivals[1:], strict=False)), default=0.0)
        return {"batches": len(batches), "samples": sum(x[1] for x in batches),
                "first_seq": batches[0][0] if batches else None,
                "last_seq": batches[-1][0] + batches[-1][1] - 1 if batches else None,
                "gaps": gaps, "missing": sum(g["missing"] for g in gaps), "lost_flags": lost_flags,
                "overlaps": dup, "max_silence_s": silence, "running": self.running,
                "last_arrival": arrivals[-1] if arrivals else None, "now": time.monotonic()}


class Agent:
    def __init__(self) -> None:
        self.clients: dict[str, Client] = {}
        self.telemetry: dict[str, Telemetry] = {}
        self.alive: dict[str, list] = {}
        self.slow = []
        self.pumps = {}
        self.slow_calls = 0

    def op_slow_calls(self, req):
        return self.slow_calls

    def op_ping(self, req):
        return {"now": time.monotonic(), "unix": time.time()}

    def op_open(self, req):
        self.clients[req["session"]] = Client(req.get("axis", "x"), config_file=req["config"],
                                              timeout_s=req.get("timeout_s", 5.0))
        return True

    def op_close(self, req):
        self.clients.pop(req["session"]).close()
        return True

    def c(self, req) -> Client:
        c = self.clients[req["session"]]
        if "axis" in req:
            c.axis = req["axis"]
        return c

    def op_status(self, req):
        return self.c(req).status()

    def op_request(self, req):
        return self.c(req).request(req["leaf"], req.get("doc"), req.get("timeout_s"))

    def op_run(self, req):
        return self.c(req).run(req["trajectory"], req.get("start_at"))

    def op_cmd(self, req):
        return self.c(req).command(req["name"])

    def op_raw_get(self, req):
        """A plain Zenoh query: how many replies, how long it took (a dropped query ends at once)."""
        c = self.c(req)
        t0 = time.monotonic()
        replies = list(c.session.get(c.key(req["leaf"]), timeout=req.get("timeout_s", 5.0)))
        return {"replies": sum(r.ok is not None for r in replies), "errors": sum(r.ok is None for r in replies),
                "elapsed_s": time.monotonic() - t0}

    def op_subscribe(self, req):
        name = req.get("name", req["session"])
        t = self.telemetry[name] = Telemetry()
        self.c(req).on_telemetry(t.add)
        return True

    def op_telemetry(self, req):
        return self.telemetry[req["name"]].summary(req.get("since"))

    def op_slow_subscribe(self, req):
        """A subscriber that never reads: its callback never returns, so the Zenoh thread that
        delivers to it blocks on the first sample and the session stops reading its socket."""
        c = self.c(req)
        never = threading.Event()

        def never_returns(sample):
            self.slow_calls += 1
            never.wait()

        self.slow.append(c.session.declare_subscriber(c.key("telemetry"), never_returns))
        return True

    def op_watch_alive(self, req):
        c = self.c(req)
        ev = self.alive[req["session"]] = []

        def on(sample):
            ev.append((str(sample.kind), str(sample.key_expr), time.monotonic()))

        c._subs.append(c.session.liveliness().declare_subscriber("piezod/*/alive", on, history=True))
        return True

    def op_alive_events(self, req):
        return [{"kind": k.split(".")[-1].lower(), "key": key, "t": t} for k, key, t in self.alive[req["session"]]]

    def op_pump(self, req):
        """Put setpoints at rate_hz from a thread until op_stop_pump (a streaming client)."""
        c = self.c(req)
        stop = threading.Event()
        period_s = 1.0 / req.get("rate_hz", 100.0)
        sent = [0]

        def run():
            while not stop.wait(period_s):
                c.setpoint(req["position_nm"])
                sent[0] += 1

        th = threading.Thread(target=run, daemon=True)
        th.start()
        self.pumps[req["session"]] = (stop, th, sent)
        return True

    def op_stop_pump(self, req):
        stop, th, sent = self.pumps.pop(req["session"])
        stop.set()
        th.join()
        return sent[0]

    def handle(self, req) -> dict:
        try:
            return {"ok": True, "result": getattr(self, "op_" + req["op"])(req)}
        except ClientError as exc:
            return {"ok": False, "code": exc.code, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - the test reads it
            return {"ok": False, "code": type(exc).__name__, "error": str(exc)}


def main() -> None:
    agent = Agent()
    print(json.dumps({"ok": True, "result": "ready"}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        print(json.dumps(agent.handle(json.loads(line))), flush=True)


if __name__ == "__main__":
    main()
