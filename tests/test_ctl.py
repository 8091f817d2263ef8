"""zenpickctl keeps its contract whatever is on the other end: exit 0 done, 1 refused,
2 usage, 3 no usable answer; never a traceback; with ``--json`` exactly one JSON
object on stdout, the result or an error object."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from zenpickd import ctl
from zenpickd.control import BUSY, REFUSED, UNIX_PATH_MAX

ROOT = Path(__file__).resolve().parents[1]


class FakeDaemon:
    """A Unix socket server in a thread; ``handler(conn, request_bytes)`` answers
    each connection (the request line is read first unless ``read=False``)."""

    def __init__(self, path: Path, handler, read: bool = True) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(16)
        self.sock.settimeout(0.2)
        self.handler, self.read = handler, read
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            with conn:
                conn.settimeout(5)
                req = b""
                if self.read:
                    with contextlib.suppress(OSError):
                        while b"\n" not in req and (chunk := conn.recv(4096)):
                            req += chunk
                with contextlib.suppress(OSError):
                    self.handler(conn, req)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sock.close()


@pytest.fixture
def fake(tmp_path):
    made = []

    def make(handler, read: bool = True) -> FakeDaemon:
        d = FakeDaemon(tmp_path / f"f{len(made)}.sock", handler, read)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


def _reply(req: bytes, **body) -> bytes:
    rid = json.loads(req)["id"]
    return json.dumps({"jsonrpc": "2.0", "id": rid, **body}).encode() + b"\n"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = ctl.main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return rc, out, err


def run_json(capsys, *argv: str) -> tuple[int, dict, str]:
    """Run with --json: stdout must be exactly one JSON object."""
    rc, out, err = run(capsys, "--json", *argv)
    obj = json.loads(out)                     # one document, nothing else on stdout
    assert isinstance(obj, dict) and out.count("\n") == 1, out
    if rc != ctl.EXIT_OK:
        assert obj["error"]["exit"] == rc and obj["error"]["message"]
    return rc, obj, err


# -- a daemon that answers ------------------------------------------------------------------
def test_result_refusal_and_busy(fake, capsys):
    def handler(conn, req):
        method = json.loads(req)["method"]
        if method == "status":
            conn.sendall(_reply(req, result={"state": "idle", "picks": 3}))
        elif method == "start":
            conn.sendall(_reply(req, error={"code": REFUSED, "message": "not calibrated"}))
        else:                                  # the connection cap's line: id null
            conn.sendall(b'{"jsonrpc": "2.0", "id": null, "error": '
                         b'{"code": -32001, "message": "busy: all 64 connections"}}\n')

    d = fake(handler)
    rc, obj, _ = run_json(capsys, "--socket", str(d.path), "status")
    assert rc == ctl.EXIT_OK and obj == {"state": "idle", "picks": 3}
    rc, out, _ = run(capsys, "--socket", str(d.path), "status")
    assert rc == ctl.EXIT_OK and "state     idle" in out
    rc, obj, err = run_json(capsys, "--socket", str(d.path), "start")
    assert rc == ctl.EXIT_REFUSED and obj["error"]["code"] == REFUSED
    assert obj["error"]["kind"] == "refused" and "not calibrated" in err
    rc, obj, _ = run_json(capsys, "--socket", str(d.path), "pause")
    assert rc == ctl.EXIT_REFUSED and obj["error"]["code"] == BUSY


def test_a_result_that_is_not_an_object_is_wrapped_and_odd_status_is_printed_raw(fake, capsys):
    d = fake(lambda conn, req: conn.sendall(_reply(req, result=["a", 1])))
    rc, obj, _ = run_json(capsys, "--socket", str(d.path), "model")
    assert rc == ctl.EXIT_OK and obj == {"result": ["a", 1]}
    d2 = fake(lambda conn, req: conn.sendall(_reply(req, result={"model": "odd",
                                                                  "drivers": 5})))
    rc, out, _ = run(capsys, "--socket", str(d2.path), "status")
    assert rc == ctl.EXIT_OK and "odd" in out


# -- a daemon that does not answer properly ---------------------------------------------------
BROKEN = {
    "closes_at_once": (lambda conn, req: None, False, "no_reply"),
    "closes_after_reading": (lambda conn, req: None, True, "no_reply"),
    "garbage": (lambda conn, req: conn.sendall(b"\x00\xffhello there\n"), True, "bad_reply"),
    "incomplete": (lambda conn, req: conn.sendall(b'{"jsonrpc": "2.0", "id": 1, "res'), True,
                   "no_reply"),
    "not_jsonrpc": (lambda conn, req: conn.sendall(b"[1, 2, 3]\n"), True, "bad_reply"),
    "wrong_id": (lambda conn, req: conn.sendall(b'{"jsonrpc": "2.0", "id": 99, '
                                                b'"result": {}}\n'), True, "bad_reply"),
    "no_result": (lambda conn, req: conn.sendall(_reply(req)), True, "bad_reply"),
    "bad_error_object": (lambda conn, req: conn.sendall(_reply(req, error="nope")), True,
                         "bad_reply"),
    "error_code_not_int": (lambda conn, req: conn.sendall(
        _reply(req, error={"code": "x", "message": "m"})), True, "bad_reply"),
    "deep_reply": (lambda conn, req: conn.sendall(b"[" * 100_000 + b"\n"), True, "bad_reply"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_daemon_that_does_not_answer_properly_is_exit_3(fake, capsys, case):
    handler, read, kind = BROKEN[case]
    d = fake(handler, read=read)
    rc, obj, err = run_json(capsys, "--timeout", "5", "--socket", str(d.path), "status")
    assert rc == ctl.EXIT_NO_DAEMON and obj["error"]["kind"] == kind, obj
    assert err.startswith("zenpickctl: ")
    rc, out, err = run(capsys, "--timeout", "5", "--socket", str(d.path), "status")
    assert rc == ctl.EXIT_NO_DAEMON and out == "" and err.count("\n") == 1


def test_a_silent_or_trickling_daemon_times_out_within_the_timeout(fake, capsys):
    def trickle(conn, req):
        with contextlib.suppress(OSError):
            for _ in range(100):
                conn.sendall(b" ")
                time.sleep(0.1)

    for handler in (lambda conn, req: time.sleep(3), trickle):
        d = fake(handler)
        t0 = time.monotonic()
        rc, obj, _ = run_json(capsys, "--timeout", "0.5", "--socket", str(d.path), "status")
        assert rc == ctl.EXIT_NO_DAEMON and obj["error"]["kind"] == "timeout"
        assert time.monotonic() - t0 < 2.5


# -- no daemon -------------------------------------------------------------------------------
def test_no_daemon_is_exit_3_with_a_json_error(tmp_path, capsys):
    absent = tmp_path / "absent.sock"
    rc, obj, err = run_json(capsys, "--socket", str(absent), "status")
    assert rc == ctl.EXIT_NO_DAEMON and obj["error"]["kind"] == "no_daemon"
    assert "not running" in err
    stale = tmp_path / "stale.sock"          # a socket file nobody listens on
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    assert run_json(capsys, "--socket", str(stale), "status")[0] == ctl.EXIT_NO_DAEMON
    plain = tmp_path / "plain"
    plain.write_text("")
    assert run_json(capsys, "--socket", str(plain), "status")[0] == ctl.EXIT_NO_DAEMON
    assert run_json(capsys, "--socket", str(tmp_path), "status")[0] == ctl.EXIT_NO_DAEMON


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to run a client as another user")
def test_permission_denied_is_exit_3():
    """A 0660 root socket in a directory anyone may enter; the client drops to nobody."""
    with tempfile.TemporaryDirectory(prefix="zpctl") as d:
        os.chmod(d, 0o755)
        path = Path(d) / "z.sock"
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(path))
        s.listen(1)
        os.chmod(path, 0o660)
        code = ("import os, sys\n"
                "from zenpickd import ctl\n"
                "os.setgid(65534); os.setuid(65534)\n"
                f"sys.exit(ctl.main(['--json', '--socket', {str(path)!r}, 'status']))\n")
        try:
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        finally:
            s.close()
    assert r.returncode == ctl.EXIT_NO_DAEMON, r.stderr
    assert json.loads(r.stdout)["error"]["kind"] == "permission"
    assert "Traceback" not in r.stderr and "permission" in r.stderr


# -- usage -----------------------------------------------------------------------------------
@pytest.mark.parametrize("timeout", ["-1", "0", "nan", "inf", "-inf", "soon", "1e400"])
def test_an_unusable_timeout_is_a_usage_error(tmp_path, capsys, timeout):
    rc, obj, err = run_json(capsys, "--timeout", timeout, "--socket",
                            str(tmp_path / "x.sock"), "status")
    assert rc == ctl.EXIT_USAGE and obj["error"]["kind"] == "usage"
    assert "--timeout" in err


def test_a_socket_path_too_long_for_af_unix_is_a_usage_error(tmp_path, capsys):
    long = tmp_path / ("d" * 60) / ("s" * (UNIX_PATH_MAX - 40))
    rc, obj, _ = run_json(capsys, "--socket", str(long), "status")
    assert rc == ctl.EXIT_USAGE and "AF_UNIX" in obj["error"]["message"]
    rc, obj, _ = run_json(capsys, "--socket", "a\0b", "status")
    assert rc == ctl.EXIT_USAGE


def test_usage_errors_and_help(tmp_path, capsys):
    assert run_json(capsys, "frobnicate")[0] == ctl.EXIT_USAGE
    assert run_json(capsys, "mode", "sideways")[0] == ctl.EXIT_USAGE
    assert run(capsys)[0] == ctl.EXIT_USAGE
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\nmode = -1\n")
    rc, _, err = run_json(capsys, "--config", str(bad), "status")
    assert rc == ctl.EXIT_USAGE and "control.mode" in err
    assert ctl.main(["--help"]) == ctl.EXIT_OK
    assert "Exit codes" in capsys.readouterr().out


def test_the_console_script_runs_without_a_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "zenpickd.ctl", "--json", "--socket",
                        str(tmp_path / "none.sock"), "status"], capture_output=True, text=True,
                       timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == ctl.EXIT_NO_DAEMON
    assert json.loads(r.stdout)["error"]["exit"] == 3 and "Traceback" not in r.stderr


def test_ctrl_c_while_waiting_is_130_without_a_traceback(fake):
    d = fake(lambda conn, req: time.sleep(5))
    p = subprocess.Popen([sys.executable, "-m", "zenpickd.ctl", "--json", "--timeout", "30",
                          "--socket", str(d.path), "status"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    time.sleep(1.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == ctl.EXIT_INTERRUPTED, err
    assert json.loads(out)["error"]["kind"] == "interrupted" and "Traceback" not in err


def test_the_status_text_shows_fault_latches_training_failure_and_disk():
    from zenpickd.ctl import _fmt_status

    text = _fmt_status({
        "state": "fault", "mode": "continuous", "homed": False, "picks": 3, "successes": 1,
        "fault": "e-stop active", "trainer": "running",
        "training": {"last_failure": {"event": "round_failed", "reason": "disk I/O error"},
                     "model_refused": "model refused by check 'size'"},
        "disk": {"warning": "400 MB free on /var/lib/zenpickd < disk.pause_free 512 MB"},
        "drivers": {"gantry": {"state": "ok", "detail": "", "latched": "e-stop active"}},
    })
    assert "gantry NOT HOMED" in text
    assert "fault     e-stop active  (`zenpickctl estop-reset`" in text
    assert "training  last failure: disk I/O error" in text
    assert "training  model refused: model refused by check 'size'" in text
    assert "disk      400 MB free" in text
    assert "gantry    ok  [stop latched: e-stop active]" in text


def test_an_overflowing_timeout_is_a_usage_error_and_json_help_is_json(capsys):
    from zenpickd.ctl import main

    assert main(["--json", "--timeout", "1e308", "status"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["error"]["exit"] == 2
    assert main(["--json", "--help"]) == 0
    assert "zenpickctl" in json.loads(capsys.readouterr().out)["help"]
