"""The control socket: JSON-RPC 2.0 over a Unix socket, one message a line.

The daemon registers methods by name; ``zenpickctl``, the tests and any
future UI speak the same protocol. Malformed or unknown requests get
JSON-RPC errors and never disturb the caller's other work.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from zenpickd.logs import get_logger

PARSE_ERROR = -32700
INVALID_REQUEST = -32600
METHOD_NOT_FOUND = -32601
INVALID_PARAMS = -32602
INTERNAL_ERROR = -32603
REFUSED = -32000  # the daemon understood and refuses (wrong state, e.g.)

MAX_LINE = 1 << 20

log = get_logger("zenpickd.control")


class RpcError(Exception):
    """Raise from a method to answer with a JSON-RPC error."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


Method = Callable[..., Awaitable[Any]]


class ControlServer:
    def __init__(self, path: Path, mode: int = 0o660) -> None:
        self.path = Path(path)
        self.mode = mode
        self.methods: dict[str, Method] = {}
        self._server: asyncio.base_events.Server | None = None

    def register(self, name: str, fn: Method) -> None:
        self.methods[name] = fn

    async def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._server = await asyncio.start_unix_server(self._client, path=str(self.path),
                                                       limit=MAX_LINE)
        os.chmod(self.path, self.mode)
        log.info("control_listening", path=str(self.path), mode=oct(self.mode))

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    writer.write(_encode(_error(None, INVALID_REQUEST, "line too long")))
                    break
                if not line:
                    break
                if not line.strip():
                    continue
                reply = await self.handle_line(line)
                if reply is not None:
                    writer.write(_encode(reply))
                    await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            with contextlib.suppress(Exception):
                writer.close()

    async def handle_line(self, line: bytes) -> dict | None:
        """One request line -> one reply (None for a notification)."""
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            return _error(None, PARSE_ERROR, f"parse error: {err}")
        if not isinstance(req, dict) or req.get("jsonrpc") != "2.0" or not isinstance(
            req.get("method"), str
        ):
            return _error(req.get("id") if isinstance(req, dict) else None, INVALID_REQUEST,
                          "expected a JSON-RPC 2.0 request object with a method")
        rid = req.get("id")
        fn = self.methods.get(req["method"])
        if fn is None:
            return _error(rid, METHOD_NOT_FOUND, f"unknown method {req['method']!r}")
        params = req.get("params", {})
        if not isinstance(params, dict):
            return _error(rid, INVALID_PARAMS, "params must be an object")
        try:
            result = await fn(**params)
        except RpcError as err:
            return _error(rid, err.code, err.message, err.data)
        except TypeError as err:
            return _error(rid, INVALID_PARAMS, f"bad params for {req['method']}: {err}")
        except Exception as err:  # a method failing must not take the daemon down
            log.exception("control_method_failed", method=req["method"])
            return _error(rid, INTERNAL_ERROR, f"{type(err).__name__}: {err}")
        if "id" not in req:
            return None
        return {"jsonrpc": "2.0", "id": rid, "result": result}


def _error(rid: Any, code: int, message: str, data: Any = None) -> dict:
    err: dict[str, Any] = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": rid, "error": err}


def _encode(msg: dict) -> bytes:
    return (json.dumps(msg, default=str) + "\n").encode()


class ControlClient:
    """Blocking client (for zenpickctl and tests)."""

    def __init__(self, path: Path | str, timeout: float = 10.0) -> None:
        self.path, self.timeout = str(path), timeout
        self._id = 0

    def call(self, method: str, timeout: float | None = None, **params: Any) -> Any:
        import socket

        self._id += 1
        msg = {"jsonrpc": "2.0", "id": self._id, "method": method, "params": params}
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout or self.timeout)
            s.connect(self.path)
            s.sendall(_encode(msg))
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    raise ConnectionError("daemon closed the connection")
                buf += chunk
        reply = json.loads(buf)
        if "error" in reply:
            e = reply["error"]
            raise RpcError(e["code"], e["message"], e.get("data"))
        return reply["result"]
