"""The control socket: JSON-RPC 2.0 over a Unix socket, one message a line.

The daemon registers methods by name; ``zenpickctl``, the tests and any
future UI speak the same protocol. Malformed or unknown requests get
JSON-RPC errors and never disturb the caller's other work.

No client can exhaust the daemon (limits from ``[control]``, see
``zenpickd.config.ControlConfig``): at most ``max_connections`` are open (at
the cap the connection that has waited longest for its client is closed for
a newcomer; when every connection is busy in a request the newcomer is
refused); a connection idle for ``idle_timeout``, a request line not complete
within ``read_timeout`` of its first byte, and a client that does not take a
reply within ``write_timeout`` are closed; a line over ``line_limit`` bytes
or nested deeper than ``max_depth`` is refused. Every refusal that can still
be answered gets one JSON-RPC error line; each kind of refusal is logged as
one JSON line at most once per ``log_interval``, with a count. accept()
failures (out of file descriptors) back off and are logged the same way.
Each command that changes something is logged with the caller's
credentials (SO_PEERCRED: pid, uid, gid).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import inspect
import json
import math
import os
import re
import socket
import struct
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zenpickd.config import SOCKET_MODES, UNIX_PATH_MAX, ControlConfig
from zenpickd.logs import RateLimited, get_logger

PARSE_ERROR = -32700
INVALID_REQUEST = -32600
METHOD_NOT_FOUND = -32601
INVALID_PARAMS = -32602
INTERNAL_ERROR = -32603
REFUSED = -32000  # the daemon understood and refuses (wrong state, e.g.)
BUSY = -32001     # no connection slot free (or the daemon is out of file descriptors)
TIMEOUT = -32002  # closed: idle, or a request line that did not complete in time

_CHUNK = 65536
_SHORT = 120                           # longest client-supplied text echoed or logged

log = get_logger("zenpickd.control")


class RpcError(Exception):
    """Raise from a method to answer with a JSON-RPC error."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


Method = Callable[..., Awaitable[Any]]


@dataclass(frozen=True)
class Peer:
    """A client's credentials from SO_PEERCRED (-1 where unknown)."""

    pid: int = -1
    uid: int = -1
    gid: int = -1

    @classmethod
    def of(cls, sock: socket.socket) -> Peer:
        try:
            raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
            return cls(*struct.unpack("3i", raw))
        except (OSError, AttributeError, struct.error):
            return cls()

    def fields(self) -> dict[str, int]:
        return {"pid": self.pid, "uid": self.uid, "gid": self.gid}


def check_socket_path(path: str | os.PathLike) -> str:
    """``path`` as a string if AF_UNIX can bind or connect it; ValueError otherwise."""
    s = os.fspath(path)
    b = os.fsencode(s)
    if not b or b"\0" in b:
        raise ValueError(f"socket path {s!r} is empty or has a NUL byte")
    if len(b) > UNIX_PATH_MAX:
        raise ValueError(f"socket path {s!r} is {len(b)} bytes; AF_UNIX allows "
                         f"{UNIX_PATH_MAX}")
    return s


# -- nesting depth, measured without recursion -------------------------------------------
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.S)
_BRACKETS = bytes(1 if c in b"[{" else 255 if c in b"]}" else 0 for c in range(256))


def too_deep(line: bytes, limit: int) -> bool:
    """True if a JSON text nests arrays/objects deeper than ``limit`` (brackets inside
    strings do not count). Linear in the line's length, no recursion; a line with
    an unterminated string may count too deep (it is not JSON anyway)."""
    if line.count(b"[") + line.count(b"{") <= limit:
        return False
    import numpy as np

    steps = np.frombuffer(_STRING.sub(b"", line).translate(_BRACKETS), np.int8)
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0)) > limit


def _reject_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def _short(x: Any) -> str:
    s = x if isinstance(x, str) else repr(x)
    return s if len(s) <= _SHORT else s[:_SHORT] + f"... ({len(s)} chars)"


def _valid_id(rid: Any) -> bool:
    return rid is None or isinstance(rid, str) or (
        isinstance(rid, int | float) and not isinstance(rid, bool)
        and math.isfinite(rid))


@dataclass(eq=False)
class _Conn:
    sock: socket.socket
    peer: Peer
    since: float
    waiting: float | None = None   # monotonic time it began waiting for its client
    task: asyncio.Task | None = None
    closed_why: str | None = None


class ControlServer:
    """The daemon's control socket. ``settings`` gives the mode and the limits
    (defaults: ``ControlConfig()``)."""

    def __init__(self, path: Path, settings: ControlConfig | None = None) -> None:
        self.path = Path(path)
        self.settings = settings or ControlConfig()
        if self.settings.mode not in SOCKET_MODES:
            raise ValueError(f"control.mode {oct(self.settings.mode)}: use 0o600 or 0o660")
        self.mode = self.settings.mode
        self.methods: dict[str, Method] = {}
        self._signatures: dict[str, inspect.Signature | None] = {}
        self._changes: set[str] = set()
        self._sock: socket.socket | None = None
        self._ino: int | None = None
        self._accept_task: asyncio.Task | None = None
        self._conns: dict[_Conn, None] = {}       # insertion-ordered set
        self._tasks: set[asyncio.Task] = set()    # one per connection, until it has ended
        self._spare: int | None = None            # a file descriptor held for EMFILE
        self.limited = RateLimited(log, self.settings.log_interval, burst=1)
        self._turn = asyncio.Lock()        # one request parsed at a time (see handle_line)
        self.commands_log = RateLimited(log, self.settings.log_interval, burst=20)
        self.counts: dict[str, int] = {}
        """Refusals by kind since start (also in the log)."""

    def register(self, name: str, fn: Method, *, changes: bool = True) -> None:
        """Serve ``fn`` as ``name``; a method that ``changes`` something is logged
        with its caller's credentials each time it is called."""
        self.methods[name] = fn
        try:
            self._signatures[name] = inspect.signature(fn)
        except (TypeError, ValueError):
            self._signatures[name] = None
        if changes:
            self._changes.add(name)
        else:
            self._changes.discard(name)

    @property
    def connections(self) -> int:
        """Open client connections."""
        return len(self._conns)

    # -- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        """Bind the socket with its mode set before it appears at ``path``."""
        path = check_socket_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        tmp: Path | None = None
        try:
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
            try:
                check_socket_path(tmp)
            except ValueError:
                tmp = None                     # no room for a temporary name: chmod in place
            target = str(tmp) if tmp is not None else path
            with contextlib.suppress(FileNotFoundError):
                os.unlink(target)
            sock.bind(target)
            os.chmod(target, self.mode)
            if tmp is not None:
                os.replace(tmp, path)          # appears with its mode, replacing a stale one
            sock.listen(min(128, 2 * self.settings.max_connections))
            sock.setblocking(False)
        except BaseException:
            sock.close()
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            raise
        self._sock = sock
        self._ino = os.stat(path).st_ino
        self._take_spare()
        self._accept_task = asyncio.get_running_loop().create_task(
            self._accept_loop(), name="control-accept")
        s = self.settings
        log.info("control_listening", path=path, mode=oct(self.mode),
                 max_connections=s.max_connections, idle_timeout_s=s.idle_timeout,
                 read_timeout_s=s.read_timeout, write_timeout_s=s.write_timeout,
                 line_limit=s.line_limit, max_depth=s.max_depth)

    async def stop(self) -> None:
        if self._accept_task is not None:
            self._accept_task.cancel()
            with contextlib.suppress(BaseException):
                await self._accept_task
            self._accept_task = None
        tasks = list(self._tasks)            # those ended for a newcomer included
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)
        for c in list(self._conns):
            self._close(c)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(OSError):
                if os.stat(self.path).st_ino == self._ino:   # still ours
                    os.unlink(self.path)
        self._drop_spare()
        self.limited.close()
        self.commands_log.close()

    # -- accepting ----------------------------------------------------------------------
    def _take_spare(self) -> None:
        if self._spare is None:
            with contextlib.suppress(OSError):
                self._spare = os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)

    def _drop_spare(self) -> None:
        if self._spare is not None:
            with contextlib.suppress(OSError):
                os.close(self._spare)
            self._spare = None

    async def _accept_loop(self) -> None:
        loop = asyncio.get_running_loop()
        backoff = 0.0
        while True:
            try:
                conn, _ = await loop.sock_accept(self._sock)
            except (InterruptedError, BlockingIOError, ConnectionAbortedError):
                continue
            except OSError as err:
                backoff = min(max(2 * backoff, 0.05), 1.0)
                out_of_fds = err.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS,
                                           errno.ENOMEM)
                self._count("accept_failed")
                self.limited("accept_failed", "control_accept_failed",
                             errno=errno.errorcode.get(err.errno, err.errno), error=str(err),
                             backoff_s=backoff, connections=len(self._conns))
                if out_of_fds:
                    self._shed_one()
                await asyncio.sleep(backoff)
                continue
            backoff = 0.0
            try:
                self._admit(conn)
            except Exception as err:           # never let one client end the accepting
                with contextlib.suppress(OSError):
                    conn.close()
                self._count("admit_failed")
                self.limited("admit_failed", "control_admit_failed", level="error",
                             exc_info=err)
            await asyncio.sleep(0)             # a burst of clients: let them be served

    def _shed_one(self) -> None:
        """Out of file descriptors: give back the spare one, take one waiting client,
        tell it why, close it, and take the spare back."""
        if self._spare is None or self._sock is None:
            return
        self._drop_spare()
        try:
            conn, _ = self._sock.accept()
        except OSError:
            pass
        else:
            self._say_and_close(conn, BUSY, "the daemon is out of file descriptors; "
                                            "try again later")
        finally:
            self._take_spare()

    def _admit(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        peer = Peer.of(sock)
        cap = self.settings.max_connections
        if len(self._conns) >= cap:
            victim = min((c for c in self._conns if c.waiting is not None),
                         key=lambda c: c.waiting, default=None)
            if victim is None:
                self._refuse("busy", peer, f"all {cap} connections are in requests")
                self._say_and_close(sock, BUSY, f"busy: all {cap} connections are in "
                                                "requests; try again")
                return
            self._refuse("evicted", victim.peer,
                         f"cap {cap} reached; waited {time.monotonic() - victim.waiting:.1f} s")
            self._end(victim, BUSY, f"closed: {cap} connections open and this one had waited "
                                    "longest for its client")
        now = time.monotonic()
        c = _Conn(sock, peer, now, waiting=now)
        self._conns[c] = None
        c.task = asyncio.get_running_loop().create_task(self._serve(c), name="control-conn")
        self._tasks.add(c.task)
        c.task.add_done_callback(self._tasks.discard)

    # -- one connection -----------------------------------------------------------------
    async def _serve(self, c: _Conn) -> None:
        loop = asyncio.get_running_loop()
        s = self.settings
        buf = b""
        started = 0.0                            # first byte of the current request line
        try:
            while True:
                now = time.monotonic()
                if c.waiting is None:
                    c.waiting = now
                timeout = s.idle_timeout - (now - c.waiting) if not buf \
                    else s.read_timeout - (now - started)
                try:
                    chunk = await asyncio.wait_for(loop.sock_recv(c.sock, _CHUNK),
                                                   max(timeout, 0.0))
                except TimeoutError:
                    if buf:
                        self._refuse("read_timeout", c.peer, f"{len(buf)} bytes, no newline")
                        self._end(c, TIMEOUT, f"closed: request line not complete within "
                                              f"{s.read_timeout:g} s")
                    else:
                        self._refuse("idle_timeout", c.peer, f"{s.idle_timeout:g} s")
                        self._end(c, TIMEOUT, f"closed: idle for {s.idle_timeout:g} s")
                    return
                if not chunk:                    # end of input: a last line without newline
                    if buf.strip():
                        await self._line(c, buf)
                    return
                if not buf:
                    started = time.monotonic()
                buf += chunk
                if b"\n" in chunk:
                    *lines, buf = buf.split(b"\n")
                    c.waiting = None
                    for line in lines:
                        if not await self._line(c, line):
                            return
                        await asyncio.sleep(0)   # other tasks (the drives' heartbeats) first
                    if buf:
                        started = time.monotonic()
                    c.waiting = time.monotonic()
                if len(buf) > s.line_limit:
                    self._line_too_long(c)
                    return
        except (ConnectionError, OSError):
            pass
        except Exception as err:                 # a bug here ends one connection, no more
            self._count("connection_failed")
            self.limited("connection_failed", "control_connection_failed", level="error",
                         exc_info=err, **c.peer.fields())
        finally:
            self._close(c)

    async def _line(self, c: _Conn, line: bytes) -> bool:
        """Answer one request line; False when the connection is to end."""
        if len(line) > self.settings.line_limit:
            self._line_too_long(c)
            return False
        if not line.strip():
            return True
        reply = await self.handle_line(line, c.peer)
        if reply is None:
            return True
        try:
            data = _encode(reply)
        except (TypeError, ValueError, RecursionError) as err:   # a result JSON cannot hold
            self._count("unencodable")
            self.limited("unencodable", "control_reply_unencodable", level="error",
                         error=_short(repr(err)))
            data = _encode(_error(reply.get("id"), INTERNAL_ERROR,
                                  f"the reply could not be encoded: {_short(str(err))}"))
        return await self._send(c, data)

    def _line_too_long(self, c: _Conn) -> None:
        lim = self.settings.line_limit
        self._refuse("line_too_long", c.peer, f"> {lim} bytes")
        self._end(c, INVALID_REQUEST, f"request line longer than {lim} bytes; closing")

    async def _send(self, c: _Conn, data: bytes) -> bool:
        try:
            n = c.sock.send(data)
        except BlockingIOError:
            n = 0
        if n == len(data):
            return True
        c.waiting = time.monotonic()     # waiting for its client to read: may be evicted
        try:
            await asyncio.wait_for(asyncio.get_running_loop().sock_sendall(c.sock, data[n:]),
                                   self.settings.write_timeout)
            c.waiting = None
        except TimeoutError:
            self._refuse("write_timeout", c.peer,
                         f"reply not taken within {self.settings.write_timeout:g} s")
            return False
        return True

    def _say_and_close(self, sock: socket.socket, code: int, message: str) -> None:
        """One error line if the socket takes it now, then close."""
        with contextlib.suppress(OSError):
            sock.send(_encode(_error(None, code, message)))
        with contextlib.suppress(OSError):
            sock.close()

    def _end(self, c: _Conn, code: int, message: str) -> None:
        """Tell the client why (if its socket takes it now) and end the connection;
        its slot is free at once, its socket closes when its task has stopped."""
        with contextlib.suppress(OSError):
            c.sock.send(_encode(_error(None, code, message)))
        c.closed_why = message
        self._conns.pop(c, None)
        if c.task is not None and c.task is not asyncio.current_task():
            c.task.cancel()

    def _close(self, c: _Conn) -> None:
        self._conns.pop(c, None)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _count(self, kind: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def _refuse(self, kind: str, peer: Peer | None, detail: str, **extra) -> None:
        self._count(kind)
        self.limited(kind, "control_refused", kind=kind, detail=detail,
                     **(peer.fields() if peer else {}), **extra)

    # -- one request --------------------------------------------------------------------
    async def handle_line(self, line: bytes, peer: Peer | None = None) -> dict | None:
        """One request line -> one reply (None for a notification)."""
        s = self.settings
        if len(line) > s.line_limit:
            self._refuse("line_too_long", peer, f"> {s.line_limit} bytes")
            return _error(None, INVALID_REQUEST, f"request line longer than {s.line_limit} "
                                                 "bytes")
        # one request is parsed at a time, each in its own turn of the loop: many clients
        # sending at once cannot hold the loop (the drives' heartbeats) for long
        async with self._turn:
            req, refusal = self._parse(line, peer)
        if refusal is not None:
            return refusal
        reply = await self._call(req, peer)
        return None if "id" not in req else reply   # a notification gets no reply at all

    def _parse(self, line: bytes, peer: Peer | None) -> tuple[dict | None, dict | None]:
        """(request, None) or (None, the error reply)."""
        s = self.settings
        if too_deep(line, s.max_depth):
            self._refuse("too_deep", peer, f"> {s.max_depth} levels")
            return None, _error(None, INVALID_REQUEST, f"request nested deeper than "
                                                       f"{s.max_depth} levels")
        try:
            req = json.loads(line, parse_constant=_reject_constant)
        except RecursionError:
            self._refuse("too_deep", peer, "parser recursion")
            return None, _error(None, INVALID_REQUEST, "request nested too deeply")
        except ValueError as err:          # JSONDecodeError, bad UTF-8, a 5000-digit number
            self._refuse("parse_error", peer, _short(str(err)))
            return None, _error(None, PARSE_ERROR, f"parse error: {_short(str(err))}")
        if not isinstance(req, dict) or req.get("jsonrpc") != "2.0" or not isinstance(
                req.get("method"), str) or not _valid_id(req.get("id")):
            rid = req.get("id") if isinstance(req, dict) and _valid_id(req.get("id")) else None
            self._refuse("invalid_request", peer, _short(line[:_SHORT]))
            return None, _error(rid, INVALID_REQUEST,
                                "expected a JSON-RPC 2.0 request object with a method "
                                "(and an id that is a string, a number or null)")
        return req, None

    async def _call(self, req: dict, peer: Peer | None) -> dict:
        rid, name = req.get("id"), req["method"]
        fn = self.methods.get(name)
        if fn is None:
            self._refuse("method_not_found", peer, _short(name))
            return _error(rid, METHOD_NOT_FOUND, f"unknown method {_short(name)!r}")
        params = req.get("params", {})
        if not isinstance(params, dict):
            self._refuse("invalid_params", peer, f"{name}: params not an object")
            return _error(rid, INVALID_PARAMS, "params must be an object")
        sig = self._signatures.get(name)
        if sig is not None:
            try:
                sig.bind(**params)
            except TypeError as err:
                self._refuse("invalid_params", peer, f"{name}: {_short(str(err))}")
                return _error(rid, INVALID_PARAMS, f"bad params for {name}: {_short(str(err))}")
        t0 = time.monotonic()
        try:
            result = await fn(**params)
        except RpcError as err:
            self._command(name, params, peer, t0, err.code, err.message)
            return _error(rid, err.code, err.message, err.data)
        except Exception as err:  # a method failing must not take the daemon down
            self._count("method_failed")
            self.limited(f"method_failed:{name}", "control_method_failed", level="error",
                         method=name, exc_info=err, **(peer.fields() if peer else {}))
            self._command(name, params, peer, t0, INTERNAL_ERROR, repr(err))
            return _error(rid, INTERNAL_ERROR, f"{type(err).__name__}: {_short(str(err))}")
        self._command(name, params, peer, t0, None, None)
        return {"jsonrpc": "2.0", "id": rid, "result": result}

    def _command(self, name: str, params: dict, peer: Peer | None, t0: float,
                 code: int | None, message: str | None) -> None:
        """Log a command that changes something, with who asked and how it ended."""
        if name not in self._changes:
            return
        fields: dict[str, Any] = {"method": name, **(peer.fields() if peer else {}),
                                  "duration_s": round(time.monotonic() - t0, 3)}
        if params:
            fields["params"] = _short(json.dumps(params, default=str))
        if code is None:
            fields["outcome"] = "ok"
        else:
            fields["outcome"], fields["code"] = "error", code
            fields["error"] = _short(message)
        # limited per caller and method: a busy script cannot hide an operator's reset
        uid = getattr(peer, "uid", None) if peer else None
        self.commands_log(f"command:{uid}:{name}", "control_command", level="info", **fields)


def _error(rid: Any, code: int, message: str, data: Any = None) -> dict:
    err: dict[str, Any] = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": rid, "error": err}


def _encode(msg: dict) -> bytes:
    return (json.dumps(msg, default=str) + "\n").encode()


# -- the client -------------------------------------------------------------------------
class NoReply(ConnectionError):
    """The daemon closed the connection without a (complete) reply."""


class BadReply(ValueError):
    """What the daemon sent is not a JSON-RPC reply to our request."""


MAX_REPLY = 16 << 20


class ControlClient:
    """Blocking client (for zenpickctl and tests). ``call`` returns the result or
    raises RpcError (the daemon answered with an error), NoReply, BadReply,
    TimeoutError (no reply within ``timeout`` s in all), ValueError (an unusable
    socket path or timeout), or the OSError of connecting (FileNotFoundError,
    ConnectionRefusedError, PermissionError, ...)."""

    def __init__(self, path: Path | str, timeout: float = 10.0) -> None:
        self.path, self.timeout = path, timeout
        self._id = 0

    def call(self, method: str, timeout: float | None = None, **params: Any) -> Any:
        t = self.timeout if timeout is None else timeout
        if not isinstance(t, int | float) or not math.isfinite(t) or t <= 0:
            raise ValueError(f"timeout {t!r}: need a finite number of seconds > 0")
        path = check_socket_path(self.path)
        self._id += 1
        msg = {"jsonrpc": "2.0", "id": self._id, "method": method, "params": params}
        deadline = time.monotonic() + t
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(t)
            while True:
                try:
                    s.connect(path)
                    break
                except BlockingIOError:       # the daemon's backlog is full: wait a little
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"not accepted within {t:g} s") from None
                    time.sleep(0.02)
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                s.sendall(_encode(msg))       # closed on us: it may have said why; read it
            buf = b""
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no reply within {t:g} s")
                s.settimeout(left)
                try:
                    chunk = s.recv(65536)
                except ConnectionResetError:
                    chunk = b""
                if not chunk:
                    raise NoReply("the daemon closed the connection "
                                  + ("mid-reply" if buf else "without a reply"))
                buf += chunk
                if len(buf) > MAX_REPLY:
                    raise BadReply(f"reply longer than {MAX_REPLY} bytes")
        return self._result(buf.split(b"\n", 1)[0])

    def _result(self, line: bytes) -> Any:
        try:
            reply = json.loads(line)
        except (ValueError, RecursionError) as err:
            raise BadReply(f"reply is not JSON: {_short(str(err))}") from None
        if not isinstance(reply, dict) or reply.get("jsonrpc") != "2.0":
            raise BadReply(f"reply is not JSON-RPC 2.0: {_short(line[:_SHORT])}")
        if "error" in reply:
            e = reply["error"]
            if not (isinstance(e, dict) and isinstance(e.get("code"), int)
                    and isinstance(e.get("message"), str)):
                raise BadReply(f"malformed error object: {_short(e)}")
            if reply.get("id") not in (self._id, None):
                raise BadReply(f"reply to request {_short(reply.get('id'))}, not {self._id}")
            raise RpcError(e["code"], e["message"], e.get("data"))
        if reply.get("id") != self._id or "result" not in reply:
            raise BadReply(f"not a reply to request {self._id}: {_short(line[:_SHORT])}")
        return reply["result"]
