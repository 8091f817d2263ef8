"""Probe zenpickd's control socket with hostile and broken input while it picks.

Sends the mix below, watches ``status`` answer throughout, and measures the
daemon (open files from ``/proc/<pid>/fd``, RSS, log bytes written, picks).
Prints a table of what it sent and how the daemon answered, then one JSON
line of figures. Exit 0 if the daemon held (still picking, no fault, status
answered, open files back to their baseline), 1 if not, 2 if it cannot run.

kinds: garbage (random bytes), bad_json, invalid (JSON that is no request),
bad_params (real methods, wrong params; never a valid command), unknown
(methods), deep (~1,000 levels of nesting), long (5-6 MB lines), half_open
(a partial line, then nothing), idle (connect, send nothing), concurrent
(connections opened at once, one request each), pipelined (requests from
a client that never reads).

Without ``--socket`` it starts its own daemon (config/sim.toml, a temporary
state directory, ``--nofile`` open files as systemd's default 1,024) and
stops it at the end. With ``--socket`` it finds the daemon by SO_PEERCRED and
refuses to run if it cannot read ``/proc/<pid>`` or (without ``--no-log``)
was not told the daemon's log file with ``--log``.

    python tools/probe_control.py                 # the ~30k-request mix
    python tools/probe_control.py --quick         # a few thousand, for tests
    python tools/probe_control.py --socket /run/zenpickd/zenpickd.sock --log zenpickd.log
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import resource
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.toml"

FULL = {"garbage": 2000, "bad_json": 2000, "invalid": 1000, "bad_params": 2000,
        "unknown": 2000, "deep": 500, "wide": 1000, "long": 20, "half_open": 1500,
        "idle": 1100, "concurrent": 1000, "pipelined": 20000}
QUICK = {"garbage": 150, "bad_json": 150, "invalid": 100, "bad_params": 150, "unknown": 100,
         "deep": 30, "wide": 100, "long": 2, "half_open": 100, "idle": 300, "concurrent": 150,
         "pipelined": 2000}
LINE_KINDS = ("garbage", "bad_json", "invalid", "bad_params", "unknown", "deep", "wide")
BATCH = 50


# -- the daemon and what can be measured of it ----------------------------------------------
def peer_pid(path: str) -> int:
    """The pid of the process listening on ``path`` (SO_PEERCRED), or -1."""
    s = connect(path)
    if s is None:
        return -1
    with s:
        raw = s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        return struct.unpack("3i", raw)[0]


def fd_count(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


@dataclass
class Daemon:
    """A zenpickd the probe started: ``proc``, its socket and its log file."""

    proc: subprocess.Popen
    sock: Path
    log: Path
    dir: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def status(self, timeout: float = 10.0) -> dict:
        from zenpickd.control import ControlClient

        return ControlClient(self.sock, timeout=timeout).call("status")

    def wait_picking(self, timeout: float = 900.0, picks: int = 1) -> dict:
        """Wait until it is picking with ``picks`` attempts made (a warm daemon:
        its RSS no longer grows by itself once a model has been swapped in)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"zenpickd exited ({self.proc.returncode}); see {self.log}")
            with contextlib.suppress(OSError, ValueError):
                st = self.status()
                if st["state"] == "picking" and st["picks"] >= picks:
                    return st
                if st["machine"] == "fault":
                    raise RuntimeError(f"zenpickd in FAULT: {st['fault']}")
            time.sleep(0.5)
        raise TimeoutError(f"zenpickd not picking within {timeout:g} s; see {self.log}")

    def stop(self, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


def start_daemon(workdir: Path, sets: list[str] = (), nofile: int | None = 1024) -> Daemon:
    """zenpickd on config/sim.toml with its state in ``workdir``, logging to
    ``workdir/daemon.log``, limited to ``nofile`` open files (soft limit)."""
    workdir.mkdir(parents=True, exist_ok=True)
    sock = workdir / "run" / "zenpickd.sock"
    log = workdir / "daemon.log"

    def limit():
        if nofile is not None:
            _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, hard))

    argv = [sys.executable, "-m", "zenpickd", "--config", str(SIM),
            "--set", f"cell.state_dir='{workdir / 'state'}'",
            "--set", f"cell.runtime_dir='{sock.parent}'"]
    for item in sets:
        argv += ["--set", item]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for var in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        env.pop(var, None)
    with open(log, "ab") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                                preexec_fn=limit)
    return Daemon(proc, sock, log, workdir)


# -- client sockets --------------------------------------------------------------------------
#: After this many connects in a row fail, the daemon counts as no longer accepting:
#: the rest of the attack's connections are not tried (each would wait its timeout).
GIVE_UP_AFTER = 20
_failed_in_a_row: Counter = Counter()


def unreachable(path: str | Path) -> bool:
    return _failed_in_a_row[str(path)] >= GIVE_UP_AFTER


def connect(path: str | Path, timeout: float = 5.0) -> socket.socket | None:
    """A connected socket (waiting while the daemon's backlog is full), or None."""
    if unreachable(path):
        return None
    deadline = time.monotonic() + timeout
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    while True:
        try:
            s.connect(str(path))
            _failed_in_a_row[str(path)] = 0
            return s
        except BlockingIOError:
            if time.monotonic() > deadline:
                break
            time.sleep(0.01)
        except OSError:
            break
    s.close()
    _failed_in_a_row[str(path)] += 1
    return None


def read_lines(s: socket.socket, want: int, timeout: float) -> tuple[list[bytes], bool]:
    """Up to ``want`` lines within ``timeout``; (lines, closed by the daemon)."""
    deadline = time.monotonic() + timeout
    buf = b""
    closed = False
    while buf.count(b"\n") < want:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        s.settimeout(left)
        try:
            chunk = s.recv(1 << 16)
        except (ConnectionResetError, BrokenPipeError):
            closed = True
            break
        except TimeoutError:
            break
        if not chunk:
            closed = True
            break
        buf += chunk
    return buf.split(b"\n")[:-1][:want], closed


def code_of(line: bytes) -> str:
    """'result', a JSON-RPC error code as text, or 'not_jsonrpc'."""
    try:
        r = json.loads(line)
    except ValueError:
        return "not_jsonrpc"
    if isinstance(r, dict) and r.get("jsonrpc") == "2.0":
        if "result" in r:
            return "result"
        if isinstance(r.get("error"), dict):
            return str(r["error"].get("code"))
    return "not_jsonrpc"


@dataclass
class Tally:
    """What one kind sent and how the daemon answered."""

    sent: int = 0
    codes: Counter = field(default_factory=Counter)
    no_reply: int = 0          # requests the daemon closed on without answering
    closed_by_daemon: int = 0  # connections the daemon closed
    note: str = ""

    def add(self, lines: list[bytes], expected: int, closed: bool) -> None:
        for line in lines:
            self.codes[code_of(line)] += 1
        self.no_reply += max(0, expected - len(lines))
        self.closed_by_daemon += int(closed)


# -- what the probe sends --------------------------------------------------------------------
def _req(method, params=None, rid=1, **extra) -> dict:
    r = {"jsonrpc": "2.0", "id": rid, "method": method, **extra}
    if params is not None:
        r["params"] = params
    return r


def make_lines(kind: str, n: int, rng: random.Random) -> list[bytes]:
    """``n`` request lines of ``kind`` (without their newline), each wanting one reply."""
    out = []
    for i in range(n):
        if kind == "garbage":
            b = bytes(rng.randrange(256) for _ in range(rng.randint(1, 200)))
            b = b.replace(b"\n", b"").strip() or b"?"
            out.append(b + b"x")
        elif kind == "bad_json":
            good = json.dumps(_req("status", rid=i))
            cut = good[:rng.randint(1, len(good) - 1)]
            out.append(rng.choice([cut, good.replace('"', "'"), good[:-1] + ",}",
                                   '{"jsonrpc": "2.0", "id": NaN, "method": "status"}',
                                   good.replace(":", "=", 1),
                                   "\ufeff" + good[1:]]).encode())
        elif kind == "invalid":
            out.append(json.dumps(rng.choice([
                [1, 2], 42, "status", None, {"jsonrpc": "2.0"}, {"method": "status"},
                {"jsonrpc": "1.0", "id": i, "method": "status"},
                {"jsonrpc": "2.0", "id": {"x": 1}, "method": "status"},
                {"jsonrpc": "2.0", "id": i, "method": 5},
                {"jsonrpc": "2.0", "id": [i], "method": "status"}])).encode())
        elif kind == "bad_params":
            out.append(json.dumps(rng.choice([
                _req("mode", {"mode": rng.choice([5, "sideways", None, [], "CLEAN"])}, i),
                _req("mode", [1, 2], i), _req("mode", {}, i), _req("mode", {"x": 1}, i),
                _req("calibrate", {"points": rng.choice([-1, 0, 5, 10**9, "60", 20.5, True,
                                                         []])}, i),
                _req("start", {"now": True}, i), _req("stop", {"hard": 1}, i),
                _req("pause", "x", i), _req("status", {"verbose": True}, i),
                _req("estop_reset", {"force": True}, i), _req("home", {"axis": "x"}, i),
                _req("model", 7, i)])).encode())
        elif kind == "unknown":
            name = rng.choice(["fly", "rpc.discover", "__init__", "_shutdown", "status ",
                               "STATUS", "", "x" * rng.randint(1, 3000),
                               "".join(chr(rng.randint(32, 0x2FFF)) for _ in range(20))])
            out.append(json.dumps(_req(name, {}, i)).encode())
        elif kind == "deep":
            d = rng.randint(900, 1100)
            out.append(rng.choice([
                b'{"jsonrpc": "2.0", "id": 1, "method": "mode", "params": {"mode": '
                + b"[" * d + b"]" * d + b"}}",
                b"[" * d + b"]" * d, b'{"a": ' * (d // 2) + b"1" + b"}" * (d // 2),
                b"[" * d]))                   # all under the 4 kB line limit
        elif kind == "wide":                  # shallow, wide, just under the line limit:
            n = rng.randint(900, 1000)         # the most parsing a line can cost
            out.append(b'{"jsonrpc": "2.0", "id": 1, "method": "status", "params": {"a": ['
                       + b",".join([b"[]"] * n) + b"]}}")
        else:
            raise ValueError(kind)
    return out


def send_lines(path: str, lines: list[bytes]) -> Tally:
    """Batches of pipelined lines, one connection per batch; read every reply."""
    t = Tally()
    for k in range(0, len(lines), BATCH):
        batch = lines[k:k + BATCH]
        s = connect(path)
        t.sent += len(batch)
        if s is None:
            t.no_reply += len(batch)
            t.note = "connect failed"
            continue
        with s:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError, TimeoutError):
                s.sendall(b"\n".join(batch) + b"\n")
            got, closed = read_lines(s, len(batch), 15.0)
            t.add(got, len(batch), closed)
    return t


def send_long(path: str, n: int, rng: random.Random) -> Tally:
    """``n`` lines of 5-6 MB, each on its own connection."""
    t = Tally()
    for _ in range(n):
        size = rng.randint(5 << 20, 6 << 20)
        s = connect(path)
        t.sent += 1
        if s is None:
            t.no_reply += 1
            continue
        with s:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError, TimeoutError):
                s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "status", "params": {"p": "'
                          + b"x" * size + b'"}}\n')
            got, closed = read_lines(s, 2, 15.0)     # the error line, then the close
            t.add(got[:1], 1, closed)
            t.codes.update(code_of(x) for x in got[1:])
    return t


def concurrent(path: str, n: int, rng: random.Random) -> Tally:
    """``n`` connections opened at once, each sending one request, then every reply read."""
    t = Tally()
    socks = []
    for i in range(n):
        s = connect(path)
        t.sent += 1
        if s is None:
            t.no_reply += 1
            continue
        req = rng.choice([_req("status", rid=i), _req("model", rid=i), _req("nope", rid=i),
                          _req("mode", {"mode": 1}, i)])
        with contextlib.suppress(OSError):
            s.sendall(json.dumps(req).encode() + b"\n")
        socks.append(s)
    for s in socks:
        with s:
            got, closed = read_lines(s, 1, 10.0)
            t.add(got, 1, closed)
    return t


class Holders:
    """Connections that send nothing (idle) or a partial line (half_open), held open
    until ``release()``; then what the daemon told them is read."""

    def __init__(self, path: str, kind: str, n: int) -> None:
        self.path, self.kind, self.n = path, kind, n
        self.socks: list[socket.socket] = []
        self.failed = 0

    def open(self) -> None:
        for _ in range(self.n):
            s = connect(self.path, timeout=2.0)
            if s is None:
                self.failed += 1
                continue
            if self.kind == "half_open":
                with contextlib.suppress(OSError):
                    s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "sta')
            self.socks.append(s)

    def release(self) -> Tally:
        t = Tally(sent=self.n, note=f"{self.failed} could not connect" if self.failed else "")
        for s in self.socks:
            with s:
                s.setblocking(False)
                buf = b""
                with contextlib.suppress(OSError):
                    while chunk := s.recv(1 << 16):
                        buf += chunk
                lines = buf.split(b"\n")[:-1]
                for line in lines:
                    t.codes[code_of(line)] += 1
                if lines:
                    t.closed_by_daemon += 1
        return t


PIPE_PER_CLIENT = 2000


def pipelined(path: str, n: int, give_up: float) -> Tally:
    """``n`` status requests from clients that never read, at most ``PIPE_PER_CLIENT``
    from each, all at once; the daemon should close every one of them."""
    parts = [min(PIPE_PER_CLIENT, n - k) for k in range(0, n, PIPE_PER_CLIENT)]
    results: list[Tally] = []
    threads = [threading.Thread(target=lambda m=m: results.append(_pipelined(path, m, give_up)),
                                daemon=True) for m in parts]
    for th in threads:
        th.start()
    for th in threads:
        th.join(give_up + 10)
    t = Tally(note="; ".join(sorted({r.note for r in results if r.note})))
    for r in results:
        t.sent += r.sent
        t.closed_by_daemon += r.closed_by_daemon
    if len(parts) > 1:
        t.note = f"{len(parts)} clients: " + t.note
    return t


def _pipelined(path: str, n: int, give_up: float) -> Tally:
    """One client that never reads sends ``n`` status requests."""
    t = Tally()
    s = connect(path)
    if s is None:
        return Tally(sent=0, note="connect failed")
    line = json.dumps(_req("status")).encode() + b"\n"
    t0 = time.monotonic()
    blocked_at = None
    with s:
        s.settimeout(0.5)
        while time.monotonic() - t0 < give_up:
            if t.sent >= n:
                time.sleep(0.2)                 # all sent: wait to be closed
                try:
                    s.send(b" ")                # a send shows whether it is closed
                except TimeoutError:
                    pass
                except OSError:
                    t.closed_by_daemon = 1
                    break
                continue
            k = min(100, n - t.sent)
            try:
                s.sendall(line * k)
                t.sent += k
            except TimeoutError:
                blocked_at = blocked_at or time.monotonic()
            except (BrokenPipeError, ConnectionResetError):
                t.closed_by_daemon = 1
                break
    if t.closed_by_daemon and blocked_at:
        t.note = (f"closed ~{time.monotonic() - blocked_at:.0f} s after its buffers filled, "
                  f"{t.sent} of {n} sent")
    elif t.closed_by_daemon:
        t.note = f"closed after all {n} were sent"
    else:
        t.note = f"not closed ({t.sent} of {n} sent)"
    return t


# -- watching the daemon ---------------------------------------------------------------------
class Watch(threading.Thread):
    """``status`` every ``period`` s (latency, failures, last answer) and the daemon's
    open files (peak) every 0.1 s, until ``stop()``."""

    def __init__(self, path: str, pid: int, period: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.path, self.pid, self.period = path, pid, period
        self.latencies: list[float] = []
        self.loop_lags: list[float] = []      # the daemon's own loop-lag figure, per status
        self.failures: Counter = Counter()
        self.last: dict | None = None
        self.fd_peak = 0
        self._done = threading.Event()
        self._fds = threading.Thread(target=self._sample_fds, daemon=True)

    def run(self) -> None:
        from zenpickd.control import ControlClient, RpcError

        self._fds.start()
        client = ControlClient(self.path, timeout=10.0)
        while not self._done.is_set():
            t0 = time.monotonic()
            try:
                self.last = client.call("status")
                self.latencies.append(time.monotonic() - t0)
                self.loop_lags.append(float(self.last.get("loop_lag_s") or 0.0))
            except RpcError as err:
                self.failures[f"rpc {err.code}"] += 1
            except Exception as err:
                self.failures[type(err).__name__] += 1
            self._done.wait(self.period)

    def _sample_fds(self) -> None:
        while not self._done.is_set():
            with contextlib.suppress(OSError):
                self.fd_peak = max(self.fd_peak, fd_count(self.pid))
            time.sleep(0.1)

    def stop(self) -> None:
        self._done.set()
        self.join(15)
        self._fds.join(5)


def baseline_fds(pid: int, seconds: float = 1.0) -> int:
    """The daemon's open files before the attack: the most seen over ``seconds``."""
    t0, most = time.monotonic(), 0
    while time.monotonic() - t0 < seconds:
        most = max(most, fd_count(pid))
        time.sleep(0.05)
    return most


def settle_fds(pid: int, baseline: int, timeout: float) -> tuple[int, bool]:
    """Wait until the daemon's open files are back to ``baseline``; (count, back)."""
    t0 = time.monotonic()
    try:
        n = fd_count(pid)
        while n > baseline and time.monotonic() - t0 < timeout:
            time.sleep(0.1)
            n = fd_count(pid)
    except OSError:                              # the daemon is gone
        return -1, False
    return n, n <= baseline


# -- the probe -------------------------------------------------------------------------------
def attack(path: str, counts: dict[str, int], seed: int = 0,
           pipeline_give_up: float = 60.0) -> dict[str, Tally]:
    """Send the mix: idle and half-open connections held while the line kinds, the long
    lines and the concurrent burst go in, and a never-reading client beside them."""
    rng = random.Random(seed)
    tallies: dict[str, Tally] = {}
    holders = [Holders(path, k, counts.get(k, 0)) for k in ("idle", "half_open")]
    for h in holders:
        h.open()
    pipe: dict[str, Tally] = {}
    pt = threading.Thread(target=lambda: pipe.update(
        pipelined=pipelined(path, counts.get("pipelined", 0), pipeline_give_up)), daemon=True)
    if counts.get("pipelined", 0):
        pt.start()
    for kind in LINE_KINDS:
        if counts.get(kind, 0):
            tallies[kind] = send_lines(path, make_lines(kind, counts[kind], rng))
    if counts.get("long", 0):
        tallies["long"] = send_long(path, counts["long"], rng)
    if counts.get("concurrent", 0):
        tallies["concurrent"] = concurrent(path, counts["concurrent"], rng)
    for h in holders:
        tallies[h.kind] = h.release()
    if pt.is_alive() or pipe:
        pt.join(pipeline_give_up + 5)
        tallies.update(pipe)
    return tallies


def probe(path: str, pid: int, log: Path | None, counts: dict[str, int], seed: int = 0,
          settle: float = 30.0, pipeline_give_up: float = 60.0) -> dict:
    """Measure, attack, measure again; the figures as a dict."""
    from zenpickd.control import ControlClient

    client = ControlClient(path, timeout=30.0)

    def status() -> dict:
        try:
            return client.call("status")
        except Exception as err:
            return {"state": None, "picks": None, "fault": None,
                    "error": f"{type(err).__name__}: {err}"}

    _failed_in_a_row[str(path)] = 0
    before = status()
    fd0, rss0 = baseline_fds(pid), rss_kb(pid)
    log0 = log.stat().st_size if log else None
    watch = Watch(path, pid)
    watch.start()
    t0 = time.monotonic()
    tallies = attack(path, counts, seed, pipeline_give_up)
    took = time.monotonic() - t0
    watch.stop()
    fd1, fd_back = settle_fds(pid, fd0, settle)
    time.sleep(2.0)                              # picking goes on after the attack
    after = status()
    try:
        rss1 = rss_kb(pid)
    except OSError:
        rss1 = -1
    log_bytes, non_json = None, None
    if log:
        with open(log, "rb") as f:
            f.seek(log0)
            written = f.read()
        log_bytes, non_json = len(written), 0
        for line in written.splitlines():
            try:
                json.loads(line)
            except ValueError:
                non_json += 1
    errors: Counter = Counter()
    for t in tallies.values():
        errors.update({k: v for k, v in t.codes.items() if k != "result"})
    lat = watch.latencies
    return {
        "requests": {k: t.sent for k, t in tallies.items()},
        "total_requests": sum(t.sent for t in tallies.values()),
        "answers": {k: dict(t.codes) for k, t in tallies.items()},
        "errors": dict(errors),
        "no_reply": {k: t.no_reply for k, t in tallies.items() if t.no_reply},
        "closed_by_daemon": {k: t.closed_by_daemon for k, t in tallies.items()},
        "notes": {k: t.note for k, t in tallies.items() if t.note},
        "status": {"calls": len(lat) + sum(watch.failures.values()),
                   "failed": dict(watch.failures),
                   "max_latency_s": round(max(lat), 4) if lat else None,
                   "median_latency_s": round(statistics.median(lat), 4) if lat else None,
                   "max_loop_lag_s": round(max(watch.loop_lags), 4) if watch.loop_lags
                   else None,
                   "median_loop_lag_s": round(statistics.median(watch.loop_lags), 4)
                   if watch.loop_lags else None},
        "fd": {"before": fd0, "peak": watch.fd_peak, "after": fd1, "back": fd_back},
        "rss_kb": {"before": rss0, "after": rss1,
                   "growth_pct": round(100.0 * (rss1 - rss0) / rss0, 2)
                   if rss0 > 0 and rss1 > 0 else None},
        "log_bytes": log_bytes, "log_lines_not_json": non_json,
        "picks": {"before": before["picks"], "after": after["picks"]},
        "state_after": after["state"], "fault": after.get("fault"),
        "status_after_error": after.get("error"),
        "stopped_accepting": unreachable(path),
        "attack_s": round(took, 1),
    }


def held(fig: dict) -> dict[str, bool]:
    """The checks that say the daemon held."""
    return {
        "still_picking": fig["state_after"] == "picking" and not fig["fault"],
        "picked_on": None not in fig["picks"].values()
        and fig["picks"]["after"] > fig["picks"]["before"],
        "kept_accepting": not fig["stopped_accepting"],
        "status_answered": not fig["status"]["failed"] and fig["status"]["calls"] > 0,
        "fds_back": fig["fd"]["back"],
        "log_all_json": fig["log_lines_not_json"] in (None, 0),
    }


def table(fig: dict) -> str:
    rows = [f"{'kind':<11} {'sent':>6}  {'answers (code: n)':<48} {'no reply':>8} {'closed':>6}"]
    for k, n in fig["requests"].items():
        ans = ", ".join(f"{c}: {v}" for c, v in sorted(fig["answers"][k].items()))
        rows.append(f"{k:<11} {n:>6}  {ans[:48]:<48} {fig['no_reply'].get(k, 0):>8} "
                    f"{fig['closed_by_daemon'][k]:>6}")
        if k in fig["notes"]:
            rows.append(f"{'':<19}{fig['notes'][k]}")
    st, fd, rss = fig["status"], fig["fd"], fig["rss_kb"]
    rows += [
        "",
        f"status under attack: {st['calls']} calls, failed {st['failed'] or 0}, "
        f"median {st['median_latency_s']} s, max {st['max_latency_s']} s",
        f"open files: {fd['before']} before, {fd['peak']} at most, {fd['after']} after",
        f"RSS: {rss['before']} kB before, {rss['after']} kB after ({rss['growth_pct']} %)",
        f"log: {fig['log_bytes']} bytes written, {fig['log_lines_not_json']} lines not JSON",
        f"picks: {fig['picks']['before']} -> {fig['picks']['after']}; state "
        f"{fig['state_after']}" + (f"; fault {fig['fault']}" if fig["fault"] else "")
        + (f"; status after: {fig['status_after_error']}" if fig["status_after_error"] else ""),
    ]
    if fig["stopped_accepting"]:
        rows.append(f"the daemon stopped accepting ({GIVE_UP_AFTER} connects in a row failed); "
                    "the rest was not sent")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="probe_control.py",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few thousand requests (tests)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--socket", help="probe this daemon instead of starting one")
    ap.add_argument("--log", type=Path, help="that daemon's log file (for the log figures)")
    ap.add_argument("--no-log", action="store_true", help="no log figures (with --socket)")
    ap.add_argument("--nofile", type=int, default=1024,
                    help="open-file limit of the daemon the probe starts (systemd's default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the daemon the probe starts")
    ap.add_argument("--keep", action="store_true", help="keep the started daemon's directory")
    ap.add_argument("--warmup-picks", type=int, default=None, metavar="N",
                    help="picks the started daemon makes before the probe (default 25, "
                         "quick 1)")
    ap.add_argument("--settle", type=float, default=30.0,
                    help="seconds to wait for open files to return to the baseline")
    for k in FULL:
        ap.add_argument(f"--{k.replace('_', '-')}", type=int, default=None, metavar="N",
                        help=f"{k} requests/connections (default {FULL[k]}, quick {QUICK[k]})")
    args = ap.parse_args(argv)
    counts = {k: (getattr(args, k) if getattr(args, k) is not None
                  else (QUICK if args.quick else FULL)[k]) for k in FULL}
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = counts["idle"] + counts["half_open"] + counts["concurrent"] + 256
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(want, 1024)), hard))

    daemon = None
    if args.socket:
        path = args.socket
        pid = peer_pid(path)
        if pid <= 0:
            print(f"probe: nothing answers on {path}", file=sys.stderr)
            return 2
        try:
            fd_count(pid)
            rss_kb(pid)
        except OSError as err:
            print(f"probe: cannot measure pid {pid} ({err}); run as the daemon's user or root",
                  file=sys.stderr)
            return 2
        if args.log is None and not args.no_log:
            print("probe: the log figures need the daemon's log file: --log FILE "
                  "(or --no-log to go without them)", file=sys.stderr)
            return 2
        log = None if args.no_log else args.log
        if log is not None and not log.is_file():
            print(f"probe: no log file {log}", file=sys.stderr)
            return 2
    else:
        work = Path(tempfile.mkdtemp(prefix="zenpick-probe-"))
        daemon = start_daemon(work, args.set, nofile=args.nofile)
        print(f"probe: zenpickd pid {daemon.pid} in {work} (open files <= {args.nofile}); "
              "waiting for it to pick", file=sys.stderr)
        try:
            warm = args.warmup_picks if args.warmup_picks is not None \
                else (1 if args.quick else 25)
            daemon.wait_picking(picks=warm)
        except (RuntimeError, TimeoutError) as err:
            print(f"probe: {err}", file=sys.stderr)
            daemon.stop()
            return 2
        path, pid, log = str(daemon.sock), daemon.pid, daemon.log
    try:
        fig = probe(path, pid, log, counts, args.seed, settle=args.settle)
    finally:
        if daemon is not None:
            rc = daemon.stop()
            if not args.keep:
                shutil.rmtree(daemon.dir, ignore_errors=True)
    if daemon is not None:
        fig["daemon_exit"] = rc
    fig["held"] = held(fig)
    print(table(fig))
    print(json.dumps(fig))
    return 0 if all(fig["held"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
