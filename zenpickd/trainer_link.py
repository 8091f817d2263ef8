"""The daemon's side of the trainer subprocess.

Runs ``python -m zenpickd.learning.trainer --schedule stdin``: the daemon
owns the schedule (it owns the clock, which in the sim runs faster than
real time) and asks for a round with a ``train`` line; the trainer answers
each round with one JSON line on stdout. A trainer that dies is restarted
with backoff; its stderr (structlog lines) passes through to ours.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path

from zenpickd.logs import get_logger

log = get_logger("zenpickd.trainer_link")

ROUND_EVENTS = {"model_published", "round_skipped", "round_failed", "waiting_for_data"}


class TrainerLink:
    def __init__(self, *, db: Path, models: Path, schema_version: int | None = None,
                 min_samples: int = 20, min_per_class: int = 3, keep: int = 5,
                 max_model_bytes: int | None = None,
                 on_published: Callable[[dict], Awaitable[None]] | None = None,
                 python: str = sys.executable, stderr=None) -> None:
        self.argv = [python, "-m", "zenpickd.learning.trainer", "--db", str(db),
                     "--models", str(models), "--schedule", "stdin",
                     "--min-samples", str(min_samples), "--min-per-class", str(min_per_class),
                     "--keep", str(keep)]
        if schema_version is not None:
            self.argv += ["--schema-version", str(int(schema_version))]
        if max_model_bytes is not None:  # the daemon's ModelLimits.max_bytes: publish no larger
            self.argv += ["--max-model-bytes", str(int(max_model_bytes))]
        self.on_published = on_published
        self.stderr = stderr  # where the trainer's logs go (None: ours)
        self.state = "starting"
        self.restarts = 0
        self.last_event: dict | None = None
        self._proc: asyncio.subprocess.Process | None = None
        self._waiters: list[asyncio.Future] = []
        self._closing = False

    async def run(self) -> None:
        backoff = 0.5
        while not self._closing:
            try:
                self._proc = await asyncio.create_subprocess_exec(
                    *self.argv, stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
                    stderr=self.stderr)
            except OSError as err:
                self.state = f"cannot start: {err}"
                log.error("trainer_spawn_failed", error=str(err))
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, 30.0)
                continue
            self.state = "running"
            log.info("trainer_started", pid=self._proc.pid)
            t0 = asyncio.get_running_loop().time()
            await self._read(self._proc)
            rc = await self._proc.wait()
            self._fail_waiters(f"trainer exited ({rc})")
            if self._closing:
                break
            self.restarts += 1
            self.state = f"restarting (exit {rc})"
            log.warning("trainer_died", returncode=rc, restarts=self.restarts, delay_s=backoff)
            if asyncio.get_running_loop().time() - t0 > 60:
                backoff = 0.5
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 30.0)

    async def _read(self, proc) -> None:
        while True:
            line = await proc.stdout.readline()
            if not line:
                return
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                log.warning("trainer_noise", line=line[:200].decode(errors="replace"))
                continue
            self.last_event = msg
            ev = msg.get("event")
            if ev == "model_published" and self.on_published is not None:
                try:
                    await self.on_published(msg)
                except Exception:
                    log.exception("model_publish_handler_failed")
            if ev in ROUND_EVENTS and self._waiters:
                fut = self._waiters.pop(0)
                if not fut.done():
                    fut.set_result(msg)

    def request_round(self) -> asyncio.Future:
        """Ask for one training round; the future gets the trainer's reply line."""
        fut = asyncio.get_running_loop().create_future()
        p = self._proc
        if p is None or p.returncode is not None or p.stdin is None:
            fut.set_result({"event": "round_failed", "reason": "trainer not running"})
            return fut
        try:
            p.stdin.write(b"train\n")
        except (BrokenPipeError, ConnectionResetError):
            fut.set_result({"event": "round_failed", "reason": "trainer pipe closed"})
            return fut
        self._waiters.append(fut)
        return fut

    def _fail_waiters(self, why: str) -> None:
        for fut in self._waiters:
            if not fut.done():
                fut.set_result({"event": "round_failed", "reason": why})
        self._waiters.clear()

    async def close(self) -> None:
        self._closing = True
        p = self._proc
        if p is None or p.returncode is not None:
            return
        with contextlib.suppress(Exception):
            p.stdin.close()
        try:
            await asyncio.wait_for(p.wait(), 5.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                p.terminate()
            try:
                await asyncio.wait_for(p.wait(), 5.0)
            except TimeoutError:
                p.kill()
        self.state = "stopped"
