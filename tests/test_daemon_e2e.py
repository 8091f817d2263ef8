"""zenpickd end to end on fake hardware, as a subprocess with config/sim.toml.

calibrate -> start -> >= 40 attempts -> a model hot-swapped in -> stop;
restart resumes with the stored attempts and the last model; SIGTERM
mid-pick exits cleanly with the store intact; notify datagrams arrive;
malformed control messages get errors while picking goes on.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from zenpickd.control import ControlClient, RpcError

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.toml"

pytestmark = pytest.mark.timeout(600)


class Daemon:
    def __init__(self, tmp: Path, *extra: str) -> None:
        self.state = tmp / "state"
        self.sock = tmp / "run" / "zenpickd.sock"
        self.notify_path = tmp / "notify.sock"
        self.notify_path.unlink(missing_ok=True)
        self.rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.rx.bind(str(self.notify_path))
        self.rx.settimeout(0.2)
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify_path), WATCHDOG_USEC="2000000")
        env.pop("WATCHDOG_PID", None)
        self.log = open(tmp / "daemon.log", "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "zenpickd", "--config", str(SIM),
             "--set", f"cell.state_dir='{self.state}'",
             "--set", f"cell.runtime_dir='{self.sock.parent}'",
             "--set", "cell.autostart=false",
             "--set", "learning.interval=15.0",
             *extra],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        self.client = ControlClient(self.sock, timeout=30)
        self.datagrams: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.datagrams.append(self.rx.recv(4096).decode())
            except (TimeoutError, BlockingIOError):
                return self.datagrams

    def call(self, method: str, **kw):
        return self.client.call(method, **kw)

    def wait_for(self, pred, timeout: float, what: str):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited ({self.proc.returncode}) waiting for {what}")
            try:
                st = self.call("status")
                if pred(st):
                    return st
            except (FileNotFoundError, ConnectionRefusedError):
                pass
            self.drain()
            time.sleep(0.3)
        raise AssertionError(f"timed out waiting for {what}")

    def terminate(self, timeout: float = 60) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout)
        self.drain()
        self.rx.close()
        self.log.close()
        return rc


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("daemon")


def _integrity(db: Path) -> tuple[str, int]:
    con = sqlite3.connect(db)
    try:
        return (con.execute("PRAGMA integrity_check").fetchone()[0],
                con.execute("SELECT COUNT(*) FROM attempts").fetchone()[0])
    finally:
        con.close()


def test_bad_config_is_refused_naming_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[picking]\nbelt_speeed = 0.1\n')
    r = subprocess.run([sys.executable, "-m", "zenpickd", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "picking.belt_speeed" in r.stderr


def test_learns_swaps_stops_and_resumes(tmp):
    d = Daemon(tmp)
    try:
        st = d.wait_for(lambda s: s["state"] == "idle", 120, "idle")
        assert not st["calibrated"]
        assert any(g.startswith("READY=1") for g in d.drain())
        with pytest.raises(RpcError, match="calibrat"):
            d.call("start")
        cal = d.client.call("calibrate", timeout=300, points=60)
        assert cal["rms_m"] < 0.002, cal
        d.call("start")
        # malformed traffic while picking: errors back, picking goes on
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(10)
            s.connect(str(d.sock))
            s.sendall(b"garbage\n{\"jsonrpc\": \"2.0\", \"id\": 1, \"method\": \"fly\"}\n")
            time.sleep(0.5)
            replies = [json.loads(x) for x in s.recv(65536).splitlines()]
        assert [r["error"]["code"] for r in replies] == [-32700, -32601]
        st = d.wait_for(lambda s: s["picks"] >= 40 and s["model"], 400, "40 picks and a model")
        assert st["state"] == "picking" and st["model_swaps"] >= 1
        version = st["model"]["version"]
        assert d.call("model")["model_version"] >= version
        assert st["drivers"]["gantry"]["state"] == "ok"
        d.call("stop")
        st = d.wait_for(lambda s: s["state"] == "idle", 60, "idle after stop")
        stored = st["attempts_stored"]
        assert d.terminate() == 0
        assert "STOPPING=1" in d.datagrams and "WATCHDOG=1" in d.datagrams
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
    ok, n = _integrity(d.state / "attempts.sqlite")
    assert ok == "ok" and n == stored

    # restart: resumes with the stored attempts and the last model, calibrated
    d2 = Daemon(tmp)
    try:
        st = d2.wait_for(lambda s: s["state"] == "idle", 120, "idle after restart")
        assert st["attempts_stored"] == stored and st["calibrated"]
        assert st["model"] and st["model"]["version"] >= version
        d2.call("start")
        d2.wait_for(lambda s: s["picks"] >= 2, 120, "picks after restart")
        time.sleep(0.3)  # somewhere inside a pick
        assert d2.terminate() == 0
    finally:
        if d2.proc.poll() is None:
            d2.proc.kill()
    ok, n = _integrity(d2.state / "attempts.sqlite")
    assert ok == "ok" and n >= stored + 2


def test_switching_use_unknown_on_a_cell_with_data_keeps_training(tmp):
    """The attempts of the runs above have feature schema 1; with the unknown mask
    switched on (schema 2) the trainer re-featurises them and a schema-2 model is
    in use within two rounds."""
    d = Daemon(tmp, "--set", "picking.use_unknown=true")
    try:
        st = d.wait_for(lambda s: s["state"] == "idle", 120, "idle")
        assert st["attempts_stored"] >= 40 and st["training"]["schema_version"] == 2
        d.call("start")
        st = d.wait_for(lambda s: (s["model"] or {}).get("schema_version") == 2
                        or s["training"]["rounds"] >= 3, 300, "a schema-2 model")
        assert st["model"]["schema_version"] == 2, st["training"]
        assert st["training"]["rounds"] <= 2, st["training"]
        assert st["training"]["last_failure"] is None, st["training"]
        assert d.terminate() == 0
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
