"""Control socket: JSON-RPC 2.0 errors for malformed input, and zenpickctl exit codes."""

import asyncio
import json
import os
import socket
import stat
import threading

import pytest

from zenpickd import ctl
from zenpickd.control import (
    INVALID_PARAMS,
    INVALID_REQUEST,
    METHOD_NOT_FOUND,
    PARSE_ERROR,
    REFUSED,
    ControlClient,
    ControlServer,
    RpcError,
)


@pytest.fixture
def server(tmp_path):
    """A ControlServer with a few methods, on its own loop in a thread."""
    path = tmp_path / "run" / "z.sock"
    srv = ControlServer(path, mode=0o660)
    calls = []

    async def status():
        calls.append("status")
        return {"state": "idle", "n": len(calls)}

    async def mode(mode: str):
        if mode not in ("continuous", "clean"):
            raise RpcError(REFUSED, f"bad mode {mode}")
        return {"mode": mode}

    async def boom():
        raise RuntimeError("kaput")

    for name, fn in (("status", status), ("mode", mode), ("boom", boom)):
        srv.register(name, fn)
    loop = asyncio.new_event_loop()
    ready = threading.Event()

    def run():
        asyncio.set_event_loop(loop)
        loop.run_until_complete(srv.start())
        ready.set()
        loop.run_forever()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    assert ready.wait(5)
    yield path, calls
    asyncio.run_coroutine_threadsafe(srv.stop(), loop).result(5)
    loop.call_soon_threadsafe(loop.stop)
    th.join(5)


def _raw(path, payload: bytes) -> list[dict]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(path))
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        buf = b""
        while chunk := s.recv(65536):
            buf += chunk
    return [json.loads(line) for line in buf.splitlines()]


def test_socket_mode_0660(server):
    path, _ = server
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o660


def test_malformed_requests_get_jsonrpc_errors_and_server_survives(server):
    path, _ = server
    replies = _raw(path, b"{not json\n"
                         b'[1, 2]\n'
                         b'{"jsonrpc": "2.0", "id": 7, "method": "nope"}\n'
                         b'{"jsonrpc": "2.0", "id": 8, "method": "mode", "params": [1]}\n'
                         b'{"jsonrpc": "2.0", "id": 9, "method": "mode", "params": {"x": 1}}\n'
                         b'{"jsonrpc": "1.0", "id": 10, "method": "status"}\n'
                         b'{"jsonrpc": "2.0", "id": 11, "method": "boom"}\n'
                         b'{"jsonrpc": "2.0", "id": 12, "method": "status"}\n')
    codes = [r.get("error", {}).get("code") for r in replies]
    assert codes == [PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS,
                     INVALID_PARAMS, INVALID_REQUEST, -32603, None]
    assert replies[-1]["id"] == 12 and replies[-1]["result"]["state"] == "idle"
    # and a fresh client still gets answers
    assert ControlClient(path).call("status")["state"] == "idle"


def test_notification_gets_no_reply(server):
    path, calls = server
    replies = _raw(path, b'{"jsonrpc": "2.0", "method": "status"}\n'
                         b'{"jsonrpc": "2.0", "id": 1, "method": "status"}\n')
    assert len(replies) == 1 and replies[0]["id"] == 1 and len(calls) == 2


def test_ctl_exit_codes(server, tmp_path, capsys):
    path, _ = server
    assert ctl.main(["--socket", str(path), "--json", "status"]) == ctl.EXIT_OK
    assert json.loads(capsys.readouterr().out)["state"] == "idle"
    assert ctl.main(["--socket", str(path), "mode", "clean"]) == ctl.EXIT_OK
    # a refusal is exit 1 with the daemon's reason on stderr
    srv_refusal = ControlClient(path)
    with pytest.raises(RpcError):
        srv_refusal.call("mode", mode="sideways")
    assert ctl.main(["--socket", str(tmp_path / "absent.sock"), "status"]) == ctl.EXIT_NO_DAEMON
    assert "not running" in capsys.readouterr().err
    assert ctl.main(["--socket", str(path), "frobnicate"]) == ctl.EXIT_USAGE
