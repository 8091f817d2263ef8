"""The trainer process: retrains the stage-2 forest on all stored attempts.

    python -m zenpickd.learning.trainer --db STATE/attempts.db --models STATE/models \\
        [--schedule interval|every-n|stdin] [--interval 10] [--n 100] [--keep 5] \\
        [--min-samples 20] [--min-per-class 3] [--seed 0] [--schema-version V] [--nice 10] \\
        [--max-model-bytes B]

Schedules: ``interval`` a round every ``--interval`` seconds (the paper's
fast mode); ``every-n`` a round each time ``--n`` new attempts have been
stored (the paper's every-100 mode); ``stdin`` a round per ``train`` line
on stdin (the daemon owns the schedule on its own, possibly simulated,
clock). A round with nothing new since the last one is skipped; no model is
made until there are ``--min-samples`` attempts with ``--min-per-class`` of
each outcome.

Attempts stored under another feature schema (the cell switched a feature
option, e.g. ``picking.use_unknown``) are re-featurised into this round's
schema from their stored raw slices (and unknown flags; attempts stored
without flags count their cells as known), so a switch never stops
training; attempts without slices are left out (counted as ``skipped``).

Protocol: stdout carries only JSON lines, one per event: ``started`` once,
then one per round: ``model_published`` (``version``, ``path``,
``manifest``), ``round_skipped``, ``waiting_for_data`` or ``round_failed``
(``reason``); ``stopping`` at the end. Logs (structlog JSON) go to stderr.
It exits 0 on SIGTERM, SIGINT, a ``quit`` line or stdin EOF (stdin mode);
a round in progress is finished first, and its model is not published.
When the daemon it serves is gone (its stdout closed: a write fails with
BrokenPipeError, or the pipe reports its reader gone between rounds) it
logs one ``trainer_stopping`` line and exits 0, with no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import select
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zenpickd.learning.forest import forest_settings, make_forest, oob_roc_auc
from zenpickd.learning.publish import (
    MAX_MODEL_BYTES,
    ManifestError,
    clean_temporaries,
    publish,
    read_manifest,
)
from zenpickd.learning.store import AttemptStore, StoreError
from zenpickd.logs import configure, get_logger

log = get_logger("zenpickd.learning.trainer")


@dataclass
class TrainerConfig:
    db: Path
    models: Path
    schema_version: int
    min_samples: int = 20
    min_per_class: int = 3
    keep: int = 5
    seed: int = 0
    max_model_bytes: int = MAX_MODEL_BYTES


class Trainer:
    """Runs rounds: read all attempts of the schema, fit, publish atomically.

    ``last_id`` is the largest attempt id the last round saw; it starts from
    the current manifest's ``max_attempt_id`` so a restarted trainer does
    not retrain on the data its last model already saw.
    """

    def __init__(self, cfg: TrainerConfig) -> None:
        self.cfg = cfg
        cfg.models.mkdir(parents=True, exist_ok=True)
        for name in clean_temporaries(cfg.models):
            log.warning("removed_partial_file", file=name)
        self.last_id = 0
        try:
            man = read_manifest(cfg.models)
            if man["feature_schema_version"] == cfg.schema_version:
                self.last_id = int(man.get("max_attempt_id", 0))
        except ManifestError:
            pass
        self._store: AttemptStore | None = None
        self.stop = threading.Event()
        # re-featurised attempts of other schemas (they never change once stored)
        self._other_x: list[np.ndarray] = []
        self._other_y: list[np.ndarray] = []
        self._other_last = 0
        self.skipped = 0

    def _open(self) -> AttemptStore | None:
        if self._store is None and self.cfg.db.exists():
            self._store = AttemptStore(self.cfg.db, readonly=True)
        return self._store

    def new_attempts(self) -> int:
        """Attempts stored since the last round (0 while there is no database)."""
        s = self._open()
        return 0 if s is None else s.count_since(self.last_id)

    def round(self) -> dict[str, Any]:
        """One round; returns the event to announce."""
        try:
            return self._round()
        except (StoreError, OSError, ValueError) as e:
            log.error("round_failed", error=f"{type(e).__name__}: {e}")
            if isinstance(e, StoreError):
                self.close()  # reopen next round
            return {"event": "round_failed", "reason": f"{type(e).__name__}: {e}"}

    def _round(self) -> dict[str, Any]:
        cfg = self.cfg
        s = self._open()
        if s is None:
            return {"event": "waiting_for_data", "reason": f"no database at {cfg.db}",
                    "sample_count": 0, "positives": 0}
        max_id = s.max_id()
        if max_id == self.last_id:
            log.debug("round_skipped", max_attempt_id=max_id)
            return {"event": "round_skipped", "reason": "nothing new", "max_attempt_id": max_id}
        t0 = time.perf_counter()
        x, y, _ = s.load_training(cfg.schema_version, max_id=max_id)
        ox, oy = self._refeaturised(s, max_id)
        if oy.size:
            x = ox if y.size == 0 else np.concatenate([x, ox])
            y = np.concatenate([y, oy])
        load_s = time.perf_counter() - t0
        self.last_id = max_id
        n, pos = int(y.shape[0]), int(y.sum())
        if n < cfg.min_samples or min(pos, n - pos) < cfg.min_per_class:
            log.info("waiting_for_data", samples=n, positives=pos,
                     min_samples=cfg.min_samples, min_per_class=cfg.min_per_class)
            return {"event": "waiting_for_data", "sample_count": n, "positives": pos,
                    "min_samples": cfg.min_samples, "min_per_class": cfg.min_per_class}
        forest = make_forest(n, seed=cfg.seed)
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "some inputs have no OOB score"
            forest.fit(x, y)
        fit_s = time.perf_counter() - t1
        oob = oob_roc_auc(forest, x, y, seed=cfg.seed)
        if self.stop.is_set():
            log.info("round_abandoned", reason="stopping", samples=n)
            return {"event": "round_failed", "reason": "stopping"}
        settings = forest_settings(n)
        settings.pop("n_jobs", None)
        fields = {
            "feature_schema_version": cfg.schema_version,
            "feature_length": int(x.shape[1]),
            "sample_count": n,
            "refeaturised": int(oy.size),
            "positives": pos,
            "max_attempt_id": max_id,
            "oob_score": oob,
            "score_kind": "out-of-bag ROC AUC",
            "training_s": round(time.perf_counter() - t0, 4),
            "fit_s": round(fit_s, 4),
            "load_s": round(load_s, 4),
            "seed": cfg.seed,
            "forest": settings,
        }
        t2 = time.perf_counter()
        manifest, path = publish(cfg.models, forest, fields, keep=cfg.keep,
                                 max_bytes=cfg.max_model_bytes)
        log.info("model_published", version=manifest["model_version"], samples=n,
                 positives=pos, oob_roc_auc=oob, fit_s=round(fit_s, 3),
                 publish_s=round(time.perf_counter() - t2, 3), bytes=manifest["file_bytes"])
        return {"event": "model_published", "version": manifest["model_version"],
                "path": str(path), "manifest": manifest}

    def _refeaturised(self, s: AttemptStore, max_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Features in this round's schema of every other-schema attempt up to
        ``max_id`` (cached: only attempts new since the last round are computed)."""
        from zenpickd.perception.features import (
            SCHEMAS,
            feature_length,
            featurize,
            schema_config,
        )
        from zenpickd.perception.handles_types import Handles

        if self.cfg.schema_version not in SCHEMAS:   # not a feature layout of ours
            return np.zeros((0, 0), np.float32), np.zeros(0, np.int8)
        fcfg = schema_config(self.cfg.schema_version)
        rows = s.load_other_schemas(self.cfg.schema_version, self._other_last, max_id)
        self._other_last = max(self._other_last, max_id)
        keep = [r for r in rows if r["slices"] is not None
                and r["slices"].shape == (3, fcfg.slice_rows, fcfg.slice_cols)]
        self.skipped += len(rows) - len(keep)
        if len(rows) > len(keep):
            log.info("attempts_without_usable_slices", skipped=len(rows) - len(keep),
                     schema_version=self.cfg.schema_version)
        for i in range(0, len(keep), 512):
            part = keep[i:i + 512]
            z = np.zeros(len(part))
            h = Handles(x=z, y=z, z=[r["z"] for r in part], angle=z,
                        opening=[r["opening"] for r in part], extra=[r["extra"] for r in part],
                        weight=z)
            sl = np.stack([r["slices"] for r in part])
            unk = None
            if fcfg.use_unknown:
                unk = np.stack([r["unknown"] if r["unknown"] is not None
                                else np.zeros(sl.shape[1:], np.uint8) for r in part])
            self._other_x.append(featurize(sl, h, fcfg, unknown_slices=unk))
            self._other_y.append(np.array([r["label"] for r in part], np.int8))
        if not self._other_y:
            return np.zeros((0, feature_length(fcfg)), np.float32), np.zeros(0, np.int8)
        return np.concatenate(self._other_x), np.concatenate(self._other_y)

    def close(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None


_out_lock = threading.Lock()


class DaemonGone(Exception):
    """The reader of our stdout is gone: nobody is left to serve."""


def _silence(stream, fd: int) -> None:
    """Point ``fd`` at /dev/null so that the interpreter's last flush of
    ``stream`` at exit cannot raise (and print) BrokenPipeError again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass


def emit(event: dict[str, Any]) -> None:
    """One JSON line on stdout (the protocol channel); DaemonGone if its reader is gone."""
    with _out_lock:
        try:
            sys.stdout.write(json.dumps(event) + "\n")
            sys.stdout.flush()
        except (BrokenPipeError, ConnectionResetError):
            _silence(sys.stdout, sys.stdout.fileno())
            raise DaemonGone("stdout closed") from None


def stdout_gone() -> bool:
    """True when stdout is a pipe or socket whose reader has closed it (checked
    without writing; a file or terminal is never gone)."""
    try:
        p = select.poll()
        p.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except (OSError, ValueError):
        return False


def _check_stdout() -> None:
    if stdout_gone():
        raise DaemonGone("stdout closed")


def _stdin_lines(q: queue.Queue) -> None:
    for line in sys.stdin:
        q.put(line.strip())
    q.put(None)  # EOF


def run(trainer: Trainer, schedule: str, interval: float, n: int, poll: float) -> str:
    """The schedule loop; returns why it stopped."""
    stop = trainer.stop
    if schedule == "stdin":
        q: queue.Queue = queue.Queue()
        threading.Thread(target=_stdin_lines, args=(q,), daemon=True).start()
        while not stop.is_set():
            try:
                cmd = q.get(timeout=poll)
            except queue.Empty:
                _check_stdout()
                continue
            if cmd is None:
                return "stdin closed"
            if cmd == "quit":
                return "quit"
            if cmd == "train":
                emit(trainer.round())
            elif cmd:
                emit({"event": "round_failed", "reason": f"unknown command {cmd[:40]!r}"})
        return "signal"
    if schedule == "interval":
        next_round = time.monotonic() + interval
        while not stop.wait(min(poll, max(0.0, next_round - time.monotonic()))):
            _check_stdout()
            if time.monotonic() >= next_round:
                emit(trainer.round())
                next_round = time.monotonic() + interval
        return "signal"
    while not stop.is_set():  # every-n
        try:
            due = trainer.new_attempts() >= n
        except StoreError as e:
            log.error("store_unreadable", error=str(e))
            trainer.close()
            due = False
        if due:
            emit(trainer.round())
        else:
            _check_stdout()
            stop.wait(poll)
    return "signal"


def _default_schema_version() -> int | None:
    try:
        from zenpickd.perception.features import schema_version
    except ImportError:
        return None
    return int(schema_version())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m zenpickd.learning.trainer",
                                 description="Retrain the stage-2 forest on stored attempts.")
    ap.add_argument("--db", type=Path, required=True, help="attempt store (SQLite)")
    ap.add_argument("--models", type=Path, required=True, help="model directory")
    ap.add_argument("--schedule", choices=("interval", "every-n", "stdin"), default="interval")
    ap.add_argument("--interval", type=float, default=10.0, help="seconds between rounds")
    ap.add_argument("--n", type=int, default=100, help="new attempts per round (every-n)")
    ap.add_argument("--keep", type=int, default=5, help="model files kept")
    ap.add_argument("--min-samples", type=int, default=20)
    ap.add_argument("--min-per-class", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--schema-version", type=int, default=None,
                    help="feature schema to train on (default: the running feature code's)")
    ap.add_argument("--poll", type=float, default=0.2, help="seconds between store polls")
    ap.add_argument("--nice", type=int, default=10, help="niceness added (picking first)")
    ap.add_argument("--max-model-bytes", type=int, default=MAX_MODEL_BYTES,
                    help="largest model file published and kept (the daemon's cap)")
    ap.add_argument("--log-level", default="info")
    args = ap.parse_args(argv)
    configure(args.log_level, stream=sys.stderr)
    for name, v, lo in (("--interval", args.interval, 1e-3), ("--n", args.n, 1),
                        ("--keep", args.keep, 1), ("--min-samples", args.min_samples, 2),
                        ("--min-per-class", args.min_per_class, 1), ("--poll", args.poll, 1e-3),
                        ("--max-model-bytes", args.max_model_bytes, 1)):
        if v < lo:
            ap.error(f"{name}: expected >= {lo}, got {v}")
    schema = args.schema_version if args.schema_version is not None else _default_schema_version()
    if schema is None:
        ap.error("--schema-version: required (zenpickd.perception.features is not importable)")
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    trainer = Trainer(TrainerConfig(db=args.db, models=args.models, schema_version=schema,
                                    min_samples=args.min_samples,
                                    min_per_class=args.min_per_class,
                                    keep=args.keep, seed=args.seed,
                                    max_model_bytes=args.max_model_bytes))

    def on_signal(signum, _frame):
        trainer.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info("trainer_started", pid=os.getpid(), schedule=args.schedule, db=str(args.db),
             models=str(args.models), schema_version=schema, last_attempt_id=trainer.last_id)
    try:
        emit({"event": "started", "pid": os.getpid(), "schedule": args.schedule,
              "schema_version": schema, "last_attempt_id": trainer.last_id})
        why = run(trainer, args.schedule, args.interval, args.n, args.poll)
        emit({"event": "stopping", "reason": why})
    except DaemonGone as e:
        why = f"daemon gone: {e}"
    except BrokenPipeError:  # a log line to a stderr that went with the daemon
        _silence(sys.stderr, 2)
        why = "daemon gone: stderr closed"
    finally:
        trainer.close()
    try:
        log.info("trainer_stopping", reason=why)
    except OSError:  # stderr went with the daemon: nothing left to tell
        _silence(sys.stderr, 2)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
