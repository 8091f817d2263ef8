"""Hot-swap of the stage-2 model: load and validate off the picking path, swap between picks.

The picking side holds a ``ModelSlot`` and calls ``slot.current()`` once per
pick: a ``LoadedModel`` or None (no model yet: stage 1 chooses at random).
A ``ModelWatcher`` watches the model directory's ``current.json``; when it
names a new version it loads that model in a worker thread, runs every
check, and only then replaces the slot's reference (one assignment, atomic
for the reader). A model that fails a check is refused with a log line that
names the check; the previous model keeps serving.

Checks, in order: ``manifest`` (present, parseable, complete), ``file``
(readable), ``checksum`` (sha256 of the bytes read equals the manifest's),
``schema_version`` and ``feature_length`` (equal the running feature
code's), ``load`` (skops, trusting only ``TRUSTED_TYPES``), ``estimator``
(a fitted two-class classifier of the right width), ``canary`` (scores of a
fixed vector are finite and in [0, 1]).
"""

from __future__ import annotations

import hashlib
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import skops.io as sio

from zenpickd.learning.publish import TRUSTED_TYPES, ManifestError, read_manifest
from zenpickd.logs import get_logger

log = get_logger("zenpickd.learning.model")

#: Threads a served model scores with (whatever the trainer fitted it with).
SCORING_JOBS = 1

CHECKS = (
    "manifest", "file", "checksum", "schema_version", "feature_length",
    "load", "estimator", "canary",
)


class ModelRefused(Exception):
    """A model failed one of the hot-swap checks; ``check`` names it."""

    def __init__(self, check: str, detail: str) -> None:
        super().__init__(f"model refused by check {check!r}: {detail}")
        self.check = check
        self.detail = detail


def canary_vectors(feature_length: int) -> np.ndarray:
    """Fixed (2, F) float32 probe: zeros and a seeded non-negative vector."""
    rng = np.random.default_rng(12345)
    return np.stack(
        [np.zeros(feature_length), np.abs(rng.standard_normal(feature_length))]
    ).astype(np.float32)


@dataclass(frozen=True)
class LoadedModel:
    """A validated model: its manifest and the classifier behind ``score``."""

    version: int
    manifest: dict[str, Any]
    path: Path
    estimator: Any

    @property
    def feature_length(self) -> int:
        return int(self.manifest["feature_length"])

    @property
    def base_rate(self) -> float:
        """Share of successes among the attempts it was trained on (0 if none)."""
        n = int(self.manifest.get("sample_count", 0))
        return int(self.manifest.get("positives", 0)) / n if n > 0 else 0.0

    def score(self, x: np.ndarray) -> np.ndarray:
        """Success scores (N,) float64 in [0, 1] (share of success votes) of X (N, F)."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.feature_length:
            raise ValueError(
                f"LoadedModel.score: expected X of shape (N, {self.feature_length}), "
                f"got {x.shape}"
            )
        if x.shape[0] == 0:
            return np.zeros(0)
        return self.estimator.predict_proba(x)[:, 1].astype(np.float64)

    def age(self, now: float) -> float:
        """Seconds since the trainer created it; ``now`` is wall time (time.time())."""
        return float(now) - float(self.manifest.get("created_at", now))


class ModelSlot:
    """Holds the model in use. ``current()`` is a plain read of one reference."""

    def __init__(self) -> None:
        self._model: LoadedModel | None = None

    def current(self) -> LoadedModel | None:
        return self._model

    def swap(self, model: LoadedModel | None) -> LoadedModel | None:
        """Put ``model`` in; returns the one it replaced."""
        old, self._model = self._model, model
        return old


def validate(
    models_dir: Path, schema_version: int, feature_length: int, manifest: dict | None = None
) -> LoadedModel:
    """Load the model ``current.json`` names and run every check; ModelRefused if one fails."""
    d = Path(models_dir)
    if manifest is None:
        try:
            manifest = read_manifest(d)
        except ManifestError as e:
            raise ModelRefused("manifest", str(e)) from None
    path = d / manifest["model_file"]
    try:
        data = path.read_bytes()  # one read: the checks and the load see the same bytes
    except OSError as e:
        raise ModelRefused("file", f"{path}: {e}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != manifest["sha256"]:
        raise ModelRefused(
            "checksum", f"{path}: sha256 {digest[:16]}..., manifest {manifest['sha256'][:16]}..."
        )
    if manifest["feature_schema_version"] != schema_version:
        raise ModelRefused(
            "schema_version",
            f"model has feature schema {manifest['feature_schema_version']}, "
            f"running feature code has {schema_version}",
        )
    if manifest["feature_length"] != feature_length:
        raise ModelRefused(
            "feature_length",
            f"model takes {manifest['feature_length']} features, "
            f"running feature code makes {feature_length}",
        )
    try:
        est = sio.loads(data, trusted=list(TRUSTED_TYPES))
    except Exception as e:  # skops raises several types for untrusted/bad files
        raise ModelRefused("load", f"{path}: {type(e).__name__}: {e}") from None
    classes = getattr(est, "classes_", None)
    if (
        not hasattr(est, "predict_proba")
        or classes is None
        or list(np.asarray(classes).tolist()) != [0, 1]
        or getattr(est, "n_features_in_", None) != feature_length
    ):
        raise ModelRefused(
            "estimator",
            f"{path}: expected a fitted classifier of classes [0, 1] on {feature_length} "
            f"features, got {type(est).__name__} classes={classes} "
            f"n_features_in_={getattr(est, 'n_features_in_', None)}",
        )
    if "n_jobs" in getattr(est, "get_params", dict)():
        # the daemon scores in one thread, as tools/bench_perception.py measures it: the
        # trainer's worker threads would compete with the event loop and the drivers
        est.set_params(n_jobs=SCORING_JOBS)
    model = LoadedModel(int(manifest["model_version"]), dict(manifest), path, est)
    try:
        s = model.score(canary_vectors(feature_length))
    except Exception as e:
        raise ModelRefused("canary", f"scoring the canary raised {type(e).__name__}: {e}") from None
    if s.shape != (2,) or not np.all(np.isfinite(s)) or s.min() < 0 or s.max() > 1:
        raise ModelRefused("canary", f"canary scores {s!r} not finite in [0, 1]")
    return model


class ModelWatcher:
    """Watches ``models_dir`` and swaps validated new models into ``slot``.

    ``poll()`` is cheap (reads the small manifest); when it names a version
    newer than the one serving (and not refused before), it starts a load
    in the worker thread and returns its Future (resolving to the
    LoadedModel, or None when refused); otherwise None. ``refresh()`` polls
    and waits (for an executor thread of the daemon). ``start(period)``
    polls from a background thread instead.
    """

    def __init__(
        self,
        models_dir: str | Path,
        schema_version: int,
        feature_length: int,
        slot: ModelSlot | None = None,
    ) -> None:
        if int(feature_length) <= 0:
            raise ValueError(f"ModelWatcher: expected feature_length > 0, got {feature_length}")
        self.models_dir = Path(models_dir)
        self.schema_version = int(schema_version)
        self.feature_length = int(feature_length)
        self.slot = slot or ModelSlot()
        self.last_refusal: ModelRefused | None = None
        self._refused: set[tuple[int, str]] = set()
        self._pending: Future | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="model-load")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def current(self) -> LoadedModel | None:
        return self.slot.current()

    def poll(self) -> Future | None:
        """Start loading the manifest's model if it is new; its Future, or None."""
        with self._lock:
            if self._pending is not None and not self._pending.done():
                return self._pending
            try:
                man = read_manifest(self.models_dir)
            except ManifestError as e:
                if (self.models_dir / "current.json").exists():
                    self._refuse(ModelRefused("manifest", str(e)), (-1, str(e)))
                return None
            key = (int(man["model_version"]), str(man["sha256"]))
            cur = self.slot.current()
            if key in self._refused or (cur is not None and cur.version >= key[0]):
                return None
            self._pending = self._pool.submit(self._load, man, key)
            return self._pending

    def load_async(self) -> Future:
        """Like ``poll`` but always returns a Future (resolving to None when nothing new)."""
        fut = self.poll()
        if fut is None:
            fut = Future()
            fut.set_result(None)
        return fut

    def refresh(self, timeout: float | None = 60.0) -> bool:
        """Poll and wait for the load; True when a new model was swapped in."""
        fut = self.poll()
        if fut is None:
            return False
        return fut.result(timeout) is not None

    def _refuse(self, err: ModelRefused, key: tuple[int, str]) -> None:
        if key in self._refused:
            return
        self._refused.add(key)
        self.last_refusal = err
        cur = self.slot.current()
        log.warning(
            "model_refused",
            check=err.check,
            detail=err.detail,
            model_version=key[0],
            serving_version=None if cur is None else cur.version,
        )

    def _load(self, man: dict, key: tuple[int, str]) -> LoadedModel | None:
        try:
            model = validate(self.models_dir, self.schema_version, self.feature_length, man)
        except ModelRefused as e:
            with self._lock:
                self._refuse(e, key)
            return None
        old = self.slot.swap(model)
        log.info(
            "model_swapped",
            model_version=model.version,
            previous_version=None if old is None else old.version,
            sample_count=man.get("sample_count"),
            oob_score=man.get("oob_score"),
        )
        return model

    def start(self, period: float = 0.5) -> None:
        """Poll every ``period`` seconds from a daemon thread until ``stop()``."""
        if self._thread is not None:
            return

        def run() -> None:
            while not self._stop.wait(period):
                try:
                    self.poll()
                except Exception as e:  # keep watching; the serving model is untouched
                    log.error("model_watch_error", error=f"{type(e).__name__}: {e}")

        self._thread = threading.Thread(target=run, name="model-watch", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the poller and the loader (waits for a load in progress)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._pool.shutdown(wait=True)
