"""The control socket of a running daemon under attack (python -m zenpickd on
config/sim.toml in a subprocess, limited to 256 open files like a tight systemd
unit): idle connections beyond the file limit, then a bounded, seeded fuzz mix of
the kinds tools/probe_control.py sends (random bytes, invalid JSON, wrong params,
unknown methods, deep nesting, 5-6 MB lines, half-open, concurrent and pipelined
clients). Throughout, ``status`` answers and the cell keeps picking; afterwards the
daemon's open files (``/proc/<pid>/fd``) are back to their baseline, its log is
small and every line of it is JSON."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools import probe_control as probe
from zenpickd.control import BUSY, TIMEOUT, ControlClient

ROOT = Path(__file__).resolve().parents[1]
NOFILE = 256
CAP = 64                                     # [control] max_connections, the default
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 8192), hard))   # for our clients
    d = probe.start_daemon(tmp_path_factory.mktemp("fuzz"), ["calibration.points=20"],
                           nofile=NOFILE)
    try:
        d.wait_picking(600)
        yield d
    finally:
        d.stop()


def _limits(pid: int) -> int:
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines():
        if line.startswith("Max open files"):
            return int(line.split()[3])
    raise AssertionError("no open-file limit")


def _log_records(path: Path, start: int = 0) -> list[dict]:
    """Every line from ``start`` on, each of which must be JSON (pybullet's C banner
    included: drivers/sim/quiet.py keeps it out)."""
    with open(path, "rb") as f:
        f.seek(start)
        return [json.loads(line) for line in f.read().splitlines()]


def test_idle_connections_beyond_the_file_limit_leave_the_cell_picking(daemon):
    """Item 1: more idle connections than the daemon may open files."""
    pid = daemon.pid
    assert _limits(pid) == NOFILE
    base = probe.baseline_fds(pid)
    log0 = daemon.log.stat().st_size
    st0 = daemon.status()
    idle: list[socket.socket] = []
    latencies, peak = [], 0
    t0 = time.monotonic()
    try:
        for wave in range(2):                       # 2 x 300 idle clients, held together
            for _ in range(300):
                s = probe.connect(daemon.sock, timeout=2.0)
                if s is not None:
                    idle.append(s)
                peak = max(peak, probe.fd_count(pid))
            assert len(idle) >= 300 * (wave + 1) - 5
            for _ in range(8):                      # status answers while they are held
                t = time.monotonic()
                st = ControlClient(daemon.sock, timeout=5).call("status")
                latencies.append(time.monotonic() - t)
                assert st["machine"] != "fault", st["fault"]
                peak = max(peak, probe.fd_count(pid))
                time.sleep(0.25)
        assert len(idle) > NOFILE
        # the cell picked on while they were held
        deadline = time.monotonic() + 60
        while daemon.status()["picks"] <= st0["picks"] and time.monotonic() < deadline:
            time.sleep(0.5)
        st1 = daemon.status()
        assert st1["picks"] > st0["picks"] and st1["state"] == "picking", st1
        # the clients the cap closed were told why, one line each
        told = []
        for s in idle:
            s.setblocking(False)
            with contextlib.suppress(OSError):
                told += [json.loads(x)["error"]["code"] for x in s.recv(4096).splitlines()]
        assert len(told) >= len(idle) - CAP and set(told) <= {BUSY, TIMEOUT}
    finally:
        for s in idle:
            s.close()
    took = time.monotonic() - t0
    assert peak <= base + CAP + 8, (peak, base)
    assert max(latencies) < 2.0, latencies
    n, back = probe.settle_fds(pid, base, 20)
    assert back, f"{n} open files, {base} before"
    written = daemon.log.stat().st_size - log0
    assert written < 64_000, f"{written} log bytes in {took:.0f} s"
    refused = [r for r in _log_records(daemon.log, log0) if r["event"] == "control_refused"]
    assert 1 <= len(refused) <= 2 * (1 + took / 10), refused       # per kind and interval


def test_bounded_fuzz_keeps_the_cell_picking_and_leaves_no_file_open(daemon):
    fig = probe.probe(str(daemon.sock), daemon.pid, daemon.log, probe.QUICK, seed=7,
                      settle=30)
    ans = fig["answers"]
    req = fig["requests"]
    assert fig["total_requests"] >= 3000
    # every request that can be answered got its JSON-RPC error, nothing else
    expected = {"garbage": {"-32700", "-32600"}, "bad_json": {"-32700"},
                "invalid": {"-32600"}, "bad_params": {"-32602"}, "unknown": {"-32601"},
                "deep": {"-32600"}, "wide": {"-32602"}, "long": {"-32600"}}
    for kind, codes in expected.items():
        assert set(ans[kind]) <= codes, (kind, ans[kind])
        assert sum(ans[kind].values()) == req[kind], (kind, ans[kind])
    assert fig["closed_by_daemon"]["long"] == req["long"]
    assert sum(ans["concurrent"].values()) == req["concurrent"]
    assert set(ans["concurrent"]) <= {"result", "-32601", "-32602", str(BUSY)}
    assert set(ans["idle"]) <= {str(BUSY), str(TIMEOUT)}
    assert set(ans["half_open"]) <= {str(BUSY), str(TIMEOUT)}
    assert fig["closed_by_daemon"]["pipelined"] == 1, fig["notes"]
    assert "not_jsonrpc" not in fig["errors"]
    # the daemon held
    assert all(probe.held(fig).values()), probe.held(fig)
    assert fig["status"]["max_latency_s"] < 2.0, fig["status"]
    # nothing a client sends holds the loop the drives' heartbeats share for long (0.78 s
    # before the control work was bounded; minutes for a huge calibrate). The daemon's
    # figure also holds pybullet's steps and the 2-core box's scheduling under the fuzz
    # client's own load, so the typical lag is held to the dead-man and only the worst
    # to a bound that unbounded work would break
    assert fig["status"]["median_loop_lag_s"] < 0.2, fig["status"]
    assert fig["status"]["max_loop_lag_s"] < 0.6, fig["status"]
    assert fig["fd"]["peak"] <= fig["fd"]["before"] + CAP + 8, fig["fd"]
    assert fig["log_bytes"] < 64_000 and fig["log_lines_not_json"] == 0
    # RSS: only a gross leak is caught here; a young daemon still grows by itself
    # (first model swaps), so the full probe's figure is the measurement
    assert fig["rss_kb"]["growth_pct"] < 30, fig["rss_kb"]


def test_probe_quick_reports_its_figures(daemon):
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "probe_control.py"), "--quick",
                        "--seed", "3", "--socket", str(daemon.sock), "--log", str(daemon.log)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    *table, last = r.stdout.strip().splitlines()
    fig = json.loads(last)
    assert all(fig["held"].values()), fig["held"]
    for key in ("requests", "errors", "status", "fd", "rss_kb", "log_bytes", "picks"):
        assert key in fig, key
    # the never-reading client is closed, whether or not it got all of its requests in
    assert 0 < fig["requests"]["pipelined"] <= probe.QUICK["pipelined"]
    assert fig["closed_by_daemon"]["pipelined"] == 1, fig["notes"]
    assert fig["status"]["max_latency_s"] is not None
    assert any(line.startswith("garbage") for line in table)


def test_probe_refuses_a_daemon_it_cannot_measure(daemon, tmp_path):
    tool = [sys.executable, str(ROOT / "tools" / "probe_control.py"), "--quick"]
    r = subprocess.run([*tool, "--socket", str(daemon.sock)], capture_output=True, text=True,
                       timeout=60, cwd=ROOT, env=ENV)
    assert r.returncode == 2 and "--log" in r.stderr
    r = subprocess.run([*tool, "--socket", str(tmp_path / "none.sock"), "--no-log"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)
    assert r.returncode == 2 and "nothing answers" in r.stderr


def test_the_daemon_stops_cleanly_after_the_attacks(daemon):
    st = daemon.status()
    assert st["state"] == "picking" and st["fault"] is None
    assert daemon.stop() == 0
    _log_records(daemon.log)
