"""Learning, the daemon's part: the model in use, the trainer subprocess and
the training schedule on the daemon's clock.

``Training`` loads the served model (``ModelWatcher``), starts the trainer
(``TrainerLink``) on the feature schema the daemon's features have, asks
for a round when the schedule says so (``maybe_train``, called by the
picking job between picks) and swaps in what the trainer publishes. It
keeps the last round's outcome and the last failure for ``status``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from zenpickd.logs import get_logger
from zenpickd.trainer_link import TrainerLink

log = get_logger("zenpickd.training")


class Training:
    def __init__(self, cfg, clock, schema_version: int, feature_length: int,
                 stderr=None) -> None:
        from zenpickd.learning.model import ModelLimits, ModelWatcher

        self.cfg, self.lc, self.clock = cfg, cfg.learning, clock
        self.schema_version, self.feature_length = int(schema_version), int(feature_length)
        self.models = ModelWatcher(
            cfg.models_dir, self.schema_version, self.feature_length,
            limits=ModelLimits(max_bytes=self.lc.max_model_bytes,
                               max_members=self.lc.max_model_members))
        self.trainer: TrainerLink | None = None
        self.stderr = stderr
        self.swaps = 0
        self.rounds = 0
        self.last_round: dict[str, Any] | None = None
        self.last_failure: dict[str, Any] | None = None
        self._seen = None
        self._last_clock = 0.0
        self._attempts_at_last = 0

    async def start(self, attempts: int, spawn) -> None:
        """Serve the newest valid model and start the trainer (``spawn(coro, name)``
        runs it as a supervised task)."""
        self._attempts_at_last = attempts
        await asyncio.get_running_loop().run_in_executor(None, self.models.refresh)
        self._seen = self.models.last_refusal   # a stale model is no round's failure
        if self.lc.schedule == "never":
            return
        self.trainer = TrainerLink(
            db=self.cfg.db_path, models=self.cfg.models_dir, schema_version=self.schema_version,
            min_samples=self.lc.min_samples, min_per_class=self.lc.min_per_class,
            keep=self.lc.keep_models, on_published=self.on_published, stderr=self.stderr,
            max_model_bytes=self.lc.max_model_bytes)
        spawn(self.trainer.run(), "trainer")

    def current(self):
        return self.models.current()

    async def on_published(self, msg: dict) -> None:
        swapped = await asyncio.get_running_loop().run_in_executor(None, self.models.refresh)
        if swapped:
            self.swaps += 1
            log.info("model_swapped", **self.model_info())
        elif self.models.last_refusal is not None and self.models.last_refusal is not self._seen:
            self._seen = self.models.last_refusal
            self._failed({"event": "model_refused", "reason": str(self.models.last_refusal)})

    def _failed(self, msg: dict) -> None:
        self.last_failure = {**msg, "wall_time": time.time()}
        log.warning("training_round_failed", reason=msg.get("reason"))

    def _round_done(self, msg: dict) -> None:
        self.last_round = msg
        self.rounds += 1
        if msg.get("event") == "round_failed":
            self._failed(msg)

    async def maybe_train(self, attempts: int) -> None:
        """Ask for a round if the schedule (on the daemon's clock) says it is due;
        with ``learning.lockstep`` wait for its answer (a simulated clock)."""
        if self.trainer is None:
            return
        now = self.clock.now()
        new = attempts - self._attempts_at_last
        lc = self.lc
        due = (lc.schedule == "interval" and now - self._last_clock >= lc.interval and new > 0) \
            or (lc.schedule == "every-n" and new >= lc.every_n)
        if not due:
            return
        self._last_clock, self._attempts_at_last = now, attempts
        reply = self.trainer.request_round()
        reply.add_done_callback(lambda f: f.cancelled() or self._round_done(f.result()))
        if lc.lockstep:
            with contextlib.suppress(asyncio.TimeoutError):
                msg = await asyncio.wait_for(asyncio.shield(reply), 120.0)
                if msg.get("event") == "model_published":
                    await self.on_published(msg)

    def model_info(self) -> dict[str, Any]:
        m = self.models.current()
        if m is None:
            return {}
        man = m.manifest
        return {"version": m.version, "samples": man.get("sample_count"),
                "schema_version": man.get("feature_schema_version"),
                "age_s": time.time() - _created(man),
                "score": man.get("oob_score", man.get("score"))}

    def status(self) -> dict[str, Any]:
        refusal = self.models.last_refusal
        return {
            "state": self.trainer.state if self.trainer else "off",
            "restarts": self.trainer.restarts if self.trainer else 0,
            "schema_version": self.schema_version,
            "rounds": self.rounds,
            "last_round": (self.last_round or {}).get("event"),
            "last_failure": self.last_failure,
            "model_refused": None if refusal is None else str(refusal),
            "model_skipped": {str(f): str(e) for f, e in self.models.skipped.items()},
        }

    async def close(self) -> None:
        if self.trainer is not None:
            try:
                await asyncio.wait_for(self.trainer.close(), 15.0)
            except TimeoutError:
                log.error("trainer_not_stopping")


def _created(man: dict) -> float:
    v = man.get("created_at")
    if isinstance(v, int | float):
        return float(v)
    try:
        from datetime import datetime

        return datetime.fromisoformat(str(v)).timestamp()
    except ValueError:
        return time.time()
