"""Control socket: JSON-RPC 2.0 errors for malformed input, the limits no client can
get past (connection cap, idle/read/write timeouts, line size, nesting), refusals
logged once per kind and interval, callers' credentials logged with commands,
the socket's mode, and accept() failures that back off."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from zenpickd import config as cfgmod
from zenpickd.config import ControlConfig
from zenpickd.control import (
    BUSY,
    INTERNAL_ERROR,
    INVALID_PARAMS,
    INVALID_REQUEST,
    METHOD_NOT_FOUND,
    PARSE_ERROR,
    REFUSED,
    TIMEOUT,
    ControlClient,
    ControlServer,
    RpcError,
    too_deep,
)

ROOT = Path(__file__).resolve().parents[1]


class Served:
    """A ControlServer with a few methods, on its own event loop in a thread.

    Methods: ``status`` (read-only), ``mode(mode)`` (changes; refuses a bad mode),
    ``boom`` (raises), ``slow`` (waits until ``release()``)."""

    def __init__(self, tmp_path: Path, **limits) -> None:
        self.path = tmp_path / "run" / "z.sock"
        self.srv = ControlServer(self.path, ControlConfig(**limits))
        self.calls: list[str] = []
        self.loop = asyncio.new_event_loop()
        self._gate: asyncio.Event | None = None
        self.in_slow = 0

        async def status():
            self.calls.append("status")
            return {"state": "idle", "n": len(self.calls)}

        async def mode(mode: str):
            if mode not in ("continuous", "clean"):
                raise RpcError(REFUSED, f"bad mode {mode}")
            return {"mode": mode}

        async def boom():
            raise RuntimeError("kaput")

        async def slow():
            self.in_slow += 1
            await self._gate.wait()
            return {"slow": "done"}

        self.srv.register("status", status, changes=False)
        for name, fn in (("mode", mode), ("boom", boom), ("slow", slow)):
            self.srv.register(name, fn)
        ready = threading.Event()

        def run():
            asyncio.set_event_loop(self.loop)
            self._gate = asyncio.Event()
            self.loop.run_until_complete(self.srv.start())
            ready.set()
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        assert ready.wait(5)

    def release(self) -> None:
        self.loop.call_soon_threadsafe(self._gate.set)

    def on_loop(self, fn):
        """Run ``fn()`` on the server's loop and return its value."""
        async def call():
            return fn()
        return asyncio.run_coroutine_threadsafe(call(), self.loop).result(5)

    def close(self) -> None:
        asyncio.run_coroutine_threadsafe(self.srv.stop(), self.loop).result(5)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture
def served(tmp_path):
    made: list[Served] = []

    def make(**limits) -> Served:
        s = Served(tmp_path / f"s{len(made)}", **limits)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def _connect(path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(str(path))
    return s


def _lines(s: socket.socket, timeout: float = 5.0) -> list[dict]:
    """Every line until the server closes (or ``timeout``)."""
    s.settimeout(timeout)
    buf = b""
    with contextlib.suppress(ConnectionResetError, TimeoutError):
        while chunk := s.recv(65536):
            buf += chunk
    return [json.loads(line) for line in buf.splitlines()]


def _raw(path, payload: bytes) -> list[dict]:
    with _connect(path) as s:
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        return _lines(s)


def _req(method: str, rid=1, **params) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": rid, "method": method,
                       "params": params}).encode() + b"\n"


def _codes(replies) -> list:
    return [r.get("error", {}).get("code") for r in replies]


def _refusals(logs, kind=None) -> list[dict]:
    return [e for e in logs if e["event"] == "control_refused"
            and (kind is None or e["kind"] == kind)]


def _wait(pred, timeout: float = 5.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


# -- the socket's mode ----------------------------------------------------------------------
@pytest.mark.parametrize("mode", [0o600, 0o660])
def test_socket_has_its_mode_and_no_temporary_file_remains(served, mode):
    s = served(mode=mode)
    assert stat.S_IMODE(os.stat(s.path).st_mode) == mode
    assert sorted(p.name for p in s.path.parent.iterdir()) == ["z.sock"]


@pytest.mark.parametrize("bad", [-1, 0o666, 0o777, 0o7777, 660, 0, True, "0660"])
def test_other_socket_modes_are_refused_at_config_load_naming_the_key(tmp_path, bad):
    with pytest.raises(cfgmod.ConfigError, match=r"control\.mode"):
        cfgmod.parse({"control": {"mode": bad}})
    p = tmp_path / "c.toml"
    p.write_text("[control]\nmode = -1\n")
    with pytest.raises(cfgmod.ConfigError, match=r"control\.mode = -1"):
        cfgmod.load(p)
    # and the server itself refuses one that bypassed validation
    with pytest.raises(ValueError, match=r"control\.mode"):
        ControlServer(tmp_path / "x.sock", ControlConfig.model_construct(mode=0o777))


@pytest.mark.parametrize("key,value", [("max_connections", 0), ("idle_timeout", -1.0),
                                       ("idle_timeout", float("nan")),
                                       ("read_timeout", float("inf")), ("line_limit", 10),
                                       ("max_depth", 1), ("max_depth", 10_000)])
def test_limits_are_validated_naming_the_key(key, value):
    with pytest.raises(cfgmod.ConfigError, match=rf"control\.{key}"):
        cfgmod.parse({"control": {key: value}})


def test_default_limits_keep_clear_of_systemds_1024_files():
    c = ControlConfig()
    assert c.max_connections <= 128 and c.line_limit <= 1 << 20 and c.max_depth <= 64
    assert c.idle_timeout <= 300 and c.read_timeout <= 60 and c.write_timeout <= 60


# -- malformed requests -----------------------------------------------------------------------
def test_malformed_requests_get_jsonrpc_errors_and_server_survives(served):
    s = served()
    with capture_logs() as logs:
        replies = _raw(s.path,
                       b"{not json\n"
                       b'[1, 2]\n'
                       b'{"jsonrpc": "2.0", "id": 7, "method": "nope"}\n'
                       b'{"jsonrpc": "2.0", "id": 8, "method": "mode", "params": [1]}\n'
                       b'{"jsonrpc": "2.0", "id": 9, "method": "mode", "params": {"x": 1}}\n'
                       b'{"jsonrpc": "1.0", "id": 10, "method": "status"}\n'
                       b'{"jsonrpc": "2.0", "id": 11, "method": "boom"}\n'
                       b'{"jsonrpc": "2.0", "id": NaN, "method": "status"}\n'
                       b'{"jsonrpc": "2.0", "id": {"a": 1}, "method": "status"}\n'
                       b'\xff\xfe\x00garbage\n'
                       b'{"jsonrpc": "2.0", "id": 12, "method": "status"}\n')
    assert _codes(replies) == [PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS,
                               INVALID_PARAMS, INVALID_REQUEST, INTERNAL_ERROR, PARSE_ERROR,
                               INVALID_REQUEST, PARSE_ERROR, None]
    assert replies[-1]["id"] == 12 and replies[-1]["result"]["state"] == "idle"
    assert [r["id"] for r in replies[:4]] == [None, None, 7, 8]
    # the failing method's traceback is one event, with the exception attached
    failed = [e for e in logs if e["event"] == "control_method_failed"]
    assert len(failed) == 1 and isinstance(failed[0]["exc_info"], RuntimeError)
    # and a fresh client still gets answers
    assert ControlClient(s.path).call("status")["state"] == "idle"


def test_notifications_get_no_reply_even_when_they_fail(served):
    s = served()
    replies = _raw(s.path, b'{"jsonrpc": "2.0", "method": "status"}\n'
                           b'{"jsonrpc": "2.0", "method": "nope"}\n'
                           b'{"jsonrpc": "2.0", "method": "mode", "params": {"x": 1}}\n'
                           b'{"jsonrpc": "2.0", "id": 1, "method": "status"}\n')
    assert len(replies) == 1 and replies[0]["id"] == 1 and s.calls == ["status", "status"]


def test_a_type_error_inside_a_method_is_an_internal_error_not_bad_params(served):
    s = served()

    async def typo(x: int = 1):
        return len(x)                        # TypeError inside, params were fine

    s.on_loop(lambda: s.srv.register("typo", typo))
    with pytest.raises(RpcError) as err:
        ControlClient(s.path).call("typo", x=3)
    assert err.value.code == INTERNAL_ERROR


def test_a_result_json_cannot_hold_is_an_internal_error_and_the_connection_goes_on(served):
    s = served()

    async def odd():
        return {(1, 2): "tuple keys"}

    s.on_loop(lambda: s.srv.register("odd", odd, changes=False))
    replies = _raw(s.path, _req("odd", 1) + _req("status", 2))
    assert _codes(replies) == [INTERNAL_ERROR, None] and replies[0]["id"] == 1


def test_a_stale_socket_file_is_replaced_and_stop_removes_only_ours(served, tmp_path):
    s = served()
    s.on_loop(lambda: None)
    path = s.path
    asyncio.run_coroutine_threadsafe(s.srv.stop(), s.loop).result(5)
    assert not path.exists()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))                    # a file left by a daemon that was killed
    stale.close()
    asyncio.run_coroutine_threadsafe(s.srv.start(), s.loop).result(5)
    assert ControlClient(path).call("status")["state"] == "idle"
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o660


def test_a_socket_path_too_long_for_af_unix_is_refused_by_name(tmp_path):
    long = tmp_path / ("x" * 120)
    with pytest.raises(cfgmod.ConfigError, match=r"control\.socket = .*AF_UNIX allows 107"):
        cfgmod.parse({"control": {"socket": str(long)}})

    async def main():
        await ControlServer(long).start()

    with pytest.raises(ValueError, match="AF_UNIX allows 107"):
        asyncio.run(main())


# -- nesting ------------------------------------------------------------------------------------
def test_too_deep_counts_brackets_outside_strings_only():
    assert not too_deep(b"[" * 32 + b"]" * 32, 32)
    assert too_deep(b"[" * 33 + b"]" * 33, 32)
    assert not too_deep(b'{"a": "' + b"[{" * 500 + b'"}', 32)
    assert not too_deep(b'{"a": "\\"' + b"[" * 500 + b'"}', 32)
    assert too_deep(b'{"a": ' * 40 + b"1" + b"}" * 40, 32)
    assert not too_deep(b"[" + b"[], " * 5000 + b"1]", 32)   # wide, not deep
    assert too_deep(b"[" * 500_000, 32)


@pytest.mark.parametrize("depth", [33, 1000, 60_000])
def test_deep_nesting_gets_one_error_line_and_the_connection_goes_on(served, depth):
    s = served(max_depth=32, line_limit=1 << 20)
    deep = b'{"jsonrpc": "2.0", "id": 1, "method": "mode", "params": {"mode": ' \
        + b"[" * depth + b"]" * depth + b"}}\n"
    with capture_logs() as logs:
        replies = _raw(s.path, deep + b"{" * depth + b"\n" + b'{"a":' * depth + b"\n"
                       + _req("status", 2))
    assert _codes(replies) == [INVALID_REQUEST] * 3 + [None]
    assert "deeper than 32" in replies[0]["error"]["message"]
    assert replies[-1]["id"] == 2
    too = _refusals(logs, "too_deep")
    assert len(too) == 1 and not any("exc_info" in e for e in logs)


def test_nesting_at_the_limit_reaches_the_method(served):
    s = served(max_depth=8)
    v = b"[" * 6 + b"]" * 6                  # request object + params object + 6 = 8
    replies = _raw(s.path, b'{"jsonrpc": "2.0", "id": 1, "method": "mode", "params": '
                           b'{"mode": ' + v + b"}}\n")
    assert _codes(replies) == [REFUSED]      # the method's own refusal, not the parser's


# -- line size -----------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [4096 + 1, 6 << 20])
def test_a_line_over_the_limit_gets_one_error_and_is_closed(served, size):
    s = served(line_limit=4096)
    t0 = time.monotonic()
    with _connect(s.path) as c:
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            c.sendall(b"x" * size + b"\n" + _req("status"))
        replies = _lines(c)
    assert _codes(replies) == [INVALID_REQUEST] and "longer than 4096" in \
        replies[0]["error"]["message"]
    assert time.monotonic() - t0 < 4
    assert ControlClient(s.path).call("status")["state"] == "idle"


def test_a_line_at_the_limit_is_read(served):
    s = served(line_limit=4096)
    pad = 4096 - len(_req("status", 1, pad="")) + 1
    line = _req("status", 1, pad="p" * pad)
    assert len(line) - 1 == 4096
    assert _codes(_raw(s.path, line)) == [INVALID_PARAMS]   # read and parsed: status takes none


# -- timeouts ------------------------------------------------------------------------------------
def test_an_idle_connection_is_told_and_closed(served):
    s = served(idle_timeout=0.5)
    with capture_logs() as logs, _connect(s.path) as c:
        t0 = time.monotonic()
        replies = _lines(c, timeout=5)
        took = time.monotonic() - t0
    assert _codes(replies) == [TIMEOUT] and "idle" in replies[0]["error"]["message"]
    assert 0.4 < took < 3
    assert len(_refusals(logs, "idle_timeout")) == 1
    _wait(lambda: s.srv.connections == 0, what="the slot to be freed")


def test_idle_means_no_request_so_a_talking_client_stays(served):
    s = served(idle_timeout=0.6)
    with _connect(s.path) as c:
        for i in range(6):                   # 1.2 s in all, a request every 0.2 s
            c.sendall(_req("status", i))
            assert json.loads(c.recv(65536))["id"] == i
            time.sleep(0.2)


def test_a_half_sent_line_is_closed_after_the_read_timeout(served):
    s = served(idle_timeout=30, read_timeout=0.5)
    with capture_logs() as logs, _connect(s.path) as c:
        c.sendall(b'{"jsonrpc": "2.0", "id": 1, "meth')
        t0 = time.monotonic()
        replies = _lines(c)
        took = time.monotonic() - t0
    assert _codes(replies) == [TIMEOUT] and "not complete" in replies[0]["error"]["message"]
    assert 0.4 < took < 3
    assert len(_refusals(logs, "read_timeout")) == 1


def test_a_trickling_line_does_not_reset_the_read_timeout(served):
    s = served(idle_timeout=30, read_timeout=0.6)
    with _connect(s.path) as c:
        t0 = time.monotonic()
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            for _ in range(40):
                c.sendall(b" ")
                time.sleep(0.05)
        replies = _lines(c)
    assert _codes(replies) == [TIMEOUT] and time.monotonic() - t0 < 4


def test_a_client_that_never_reads_is_closed_after_the_write_timeout(served):
    s = served(write_timeout=0.5)
    with capture_logs() as logs, _connect(s.path) as hog:
        hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sent, t0 = 0, time.monotonic()
        hog.settimeout(0.2)
        closed = False
        while time.monotonic() - t0 < 10:
            try:
                hog.sendall(_req("status", sent) * 100)
                sent += 100
            except TimeoutError:
                if s.srv.connections == 0:
                    break
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
            # meanwhile other clients are served
            if sent % 1000 == 0:
                assert ControlClient(s.path, timeout=2).call("status")["state"] == "idle"
        _wait(lambda: s.srv.connections == 0, what="the non-reader to be closed")
        took = time.monotonic() - t0
    assert closed or s.srv.connections == 0
    assert took < 8
    assert len(_refusals(logs, "write_timeout")) == 1


# -- the connection cap ------------------------------------------------------------------------
def test_at_the_cap_the_longest_waiting_connection_makes_room(served):
    s = served(max_connections=4)
    hogs = [_connect(s.path) for _ in range(4)]
    _wait(lambda: s.srv.connections == 4, what="4 connections")
    try:
        with capture_logs() as logs:
            assert ControlClient(s.path).call("status")["state"] == "idle"
        first = _lines(hogs[0], timeout=2)
        assert _codes(first) == [BUSY] and "waited longest" in first[0]["error"]["message"]
        assert len(_refusals(logs, "evicted")) == 1
        assert s.srv.connections <= 4
    finally:
        for h in hogs:
            h.close()


def test_when_every_connection_is_busy_a_newcomer_gets_one_error_line(served):
    s = served(max_connections=3)
    busy = [_connect(s.path) for _ in range(3)]
    try:
        for i, b in enumerate(busy):
            b.sendall(_req("slow", i))
        _wait(lambda: s.in_slow == 3, what="3 slow calls")
        with capture_logs() as logs, pytest.raises(RpcError) as err:
            ControlClient(s.path).call("status")
        assert err.value.code == BUSY and "busy" in err.value.message
        assert len(_refusals(logs, "busy")) == 1
        s.release()
        for i, b in enumerate(busy):
            b.settimeout(5)
            assert json.loads(b.recv(65536))["id"] == i
            b.close()
        _wait(lambda: s.srv.connections == 0, what="the slots to be freed")
        assert ControlClient(s.path).call("status")["state"] == "idle"
    finally:
        for b in busy:
            b.close()


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_a_thousand_connections_leave_no_file_open(served):
    s = served(max_connections=16)
    ControlClient(s.path).call("status")
    base = _fds()
    peak_conns = 0
    socks = []
    for i in range(1000):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.settimeout(5)
        try:
            c.connect(str(s.path))
            if i % 3 == 0:
                c.sendall(_req("status", i))
        except (BlockingIOError, ConnectionResetError, BrokenPipeError, TimeoutError):
            pass
        socks.append(c)
        peak_conns = max(peak_conns, s.srv.connections)
    assert peak_conns <= 16
    assert ControlClient(s.path, timeout=5).call("status")["state"] == "idle"
    for c in socks:
        c.close()
    _wait(lambda: s.srv.connections == 0, what="all connections to close")
    _wait(lambda: _fds() <= base, what=f"fds back to {base}")


# -- logs ---------------------------------------------------------------------------------------
def test_refusals_are_logged_once_per_kind_and_interval_with_a_count(served):
    s = served(log_interval=0.5)
    bad = b"{nope\n" * 300 + b'{"jsonrpc": "2.0", "id": 1, "method": "x"}\n' * 300
    with capture_logs() as logs:
        replies = _raw(s.path, bad)
        assert _codes(replies) == [PARSE_ERROR] * 300 + [METHOD_NOT_FOUND] * 300
        time.sleep(1.0)                      # the window ends: one line says how many
    assert len(_refusals(logs, "parse_error")) == 1
    assert len(_refusals(logs, "method_not_found")) == 1
    summary = {e["key"]: e["suppressed"] for e in logs if e["event"] == "log_suppressed"}
    assert summary == {"parse_error": 299, "method_not_found": 299}
    assert s.srv.counts["parse_error"] == 300


def test_commands_that_change_something_are_logged_with_the_callers_credentials(served):
    s = served()
    with capture_logs() as logs:
        c = ControlClient(s.path)
        c.call("status")
        c.call("mode", mode="clean")
        with pytest.raises(RpcError):
            c.call("mode", mode="sideways")
    cmds = [e for e in logs if e["event"] == "control_command"]
    assert [(e["method"], e["outcome"]) for e in cmds] == [("mode", "ok"), ("mode", "error")]
    for e in cmds:
        assert (e["pid"], e["uid"], e["gid"]) == (os.getpid(), os.getuid(), os.getgid())
    assert cmds[1]["code"] == REFUSED and "sideways" in cmds[1]["error"]
    assert "clean" in cmds[0]["params"]


# -- accept() failures ---------------------------------------------------------------------------
_EMFILE_SCRIPT = textwrap.dedent("""
    import asyncio, io, json, os, resource, sys, time
    from pathlib import Path
    from zenpickd import logs
    from zenpickd.config import ControlConfig
    from zenpickd.control import ControlServer
    out = io.StringIO()
    logs.configure(stream=out)
    resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))

    async def main():
        srv = ControlServer(Path(sys.argv[1]), ControlConfig(log_interval=60))
        async def status():
            return {"ok": 1}
        srv.register("status", status, changes=False)
        await srv.start()
        hog = []
        try:
            while True:
                hog.append(os.open(os.devnull, os.O_RDONLY))
        except OSError:
            pass
        print("FULL", flush=True)
        c0 = time.process_time()
        await asyncio.sleep(float(sys.argv[2]))
        cpu = time.process_time() - c0
        for fd in hog:
            os.close(fd)
        print("FREED", flush=True)
        await asyncio.sleep(float(sys.argv[3]))
        await srv.stop()
        print(json.dumps({"cpu_s": cpu, "log": out.getvalue()}), flush=True)

    asyncio.run(main())
""")


def test_out_of_file_descriptors_accept_backs_off_and_recovers(tmp_path):
    sock = tmp_path / "e.sock"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", _EMFILE_SCRIPT, str(sock), "3", "4"],
                         stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout.readline().strip() == "FULL"
        waiting = []
        told = []
        for _ in range(5):                   # clients arrive while the daemon has no fds
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.settimeout(3)
            c.connect(str(sock))
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                c.sendall(_req("status"))
            waiting.append(c)
        for c in waiting:                    # each is told why (one at a time, backing off)
            with contextlib.suppress(TimeoutError, ConnectionResetError):
                told += _lines(c, timeout=3.5)
        assert p.stdout.readline().strip() == "FREED"
        assert ControlClient(sock, timeout=3).call("status") == {"ok": 1}
        result = json.loads(p.stdout.readline())
    finally:
        for c in waiting:
            c.close()
        p.kill()
        p.wait(10)
    assert told and all(r["error"]["code"] == BUSY for r in told)
    assert "file descriptors" in told[0]["error"]["message"]
    lines = [json.loads(x) for x in result["log"].splitlines()]
    failed = [e for e in lines if e["event"] == "control_accept_failed"]
    assert len(failed) == 1 and failed[0]["errno"] == "EMFILE"
    assert result["cpu_s"] < 0.5, result["cpu_s"]     # backed off, did not spin

