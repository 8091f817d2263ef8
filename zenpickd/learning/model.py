"""Hot-swap of the stage-2 model: load and validate off the picking path, swap between picks.

The picking side holds a ``ModelSlot`` and calls ``slot.current()`` once per
pick: a ``LoadedModel`` or None (no model yet: stage 1 chooses at random).
A ``ModelWatcher`` watches the model directory's ``current.json``; when it
names a new version it loads that model in a worker thread, runs every
check, and only then replaces the slot's reference (one assignment, atomic
for the reader). A model that fails a check is refused with a log line that
names the check; the previous model keeps serving. When ``current.json``
gives no usable model (missing, unreadable, or its model refused), the
watcher falls back to the trainer's other published files, newest first,
each checked against the manifest kept beside it.

Checks, in order: ``manifest`` (present, parseable, complete), ``file``
(a regular file, readable), ``size`` (at most ``ModelLimits.max_bytes`` on
disk, checked before reading; a zip directory of at most ``max_members``
stored or deflated members declaring at most ``max_bytes`` unpacked, each
member inflating to exactly its declared size, checked in constant memory
before anything is loaded), ``checksum`` (sha256 of the bytes read equals
the manifest's), ``schema_version`` and ``feature_length`` (equal the
running feature code's), ``load`` (skops, trusting only
``TRUSTED_TYPES``), ``estimator`` (exactly the trainer's forest type with
its tree type, two classes, the right width), ``canary`` (scores of a fixed
vector are finite and in [0, 1]).
"""

from __future__ import annotations

import hashlib
import io
import struct
import threading
import zipfile
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import skops.io as sio

from zenpickd.learning.publish import (
    MANIFEST_NAME,
    MAX_MODEL_BYTES,
    TRUSTED_TYPES,
    FileTooLarge,
    ManifestError,
    read_capped,
    read_manifest,
    read_sidecar,
    sidecar_versions,
)
from zenpickd.logs import get_logger

log = get_logger("zenpickd.learning.model")

#: Threads a served model scores with (whatever the trainer fitted it with).
SCORING_JOBS = 1

CHECKS = (
    "manifest", "file", "size", "checksum", "schema_version", "feature_length",
    "load", "estimator", "canary",
)

#: The estimator types a model file may hold: the forest the trainer makes
#: (``forest.make_forest``) and the tree type inside it, as module.qualname.
ALLOWED_ESTIMATOR = "sklearn.ensemble._forest.ExtraTreesClassifier"
ALLOWED_TREE = "sklearn.tree._classes.ExtraTreeClassifier"
#: Most published files tried, newest first, when falling back from current.json.
MAX_FALLBACK = 16


@dataclass(frozen=True)
class ModelLimits:
    """Caps a model file must stay under before any byte of it is unpacked or loaded.

    ``max_bytes``: bytes on disk, and bytes unpacked (all members together);
    ``max_members``: members of the zip archive. Defaults from measured files
    (the trainer's forest at 50,000 attempts: 2.2 MB on disk, 7.1 MB
    unpacked, 502 members) with a margin of 4x and more.
    """

    max_bytes: int = MAX_MODEL_BYTES
    max_members: int = 2048

    def __post_init__(self) -> None:
        if self.max_bytes < 1 or self.max_members < 1:
            raise ValueError(f"ModelLimits: expected caps >= 1, got {self}")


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
    models_dir: Path,
    schema_version: int,
    feature_length: int,
    manifest: dict | None = None,
    limits: ModelLimits | None = None,
) -> LoadedModel:
    """Load the model ``manifest`` (default: ``current.json``) names and run every
    check; ModelRefused naming the first that fails."""
    d = Path(models_dir)
    limits = limits or ModelLimits()
    if manifest is None:
        try:
            manifest = read_manifest(d)
        except ManifestError as e:
            raise ModelRefused("manifest", str(e)) from None
    path = d / manifest["model_file"]
    try:
        data = read_capped(path, limits.max_bytes)  # one read: checks and load see these bytes
    except FileTooLarge as e:
        raise ModelRefused("size", f"{path}: {e.size} bytes on disk, cap {e.cap}") from None
    except OSError as e:
        raise ModelRefused("file", f"{path}: {e}") from None
    unreadable = check_archive(data, limits, str(path))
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
    if unreadable is not None:  # skops is never handed an archive we could not read
        raise ModelRefused("load", f"{path}: {unreadable}")
    try:
        est = sio.loads(data, trusted=list(TRUSTED_TYPES))
    except Exception as e:  # skops raises several types for untrusted/bad files
        raise ModelRefused("load", f"{path}: {type(e).__name__}: {e}") from None
    problem = estimator_problem(est, feature_length)
    if problem is not None:
        raise ModelRefused("estimator", f"{path}: {problem}")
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


_CD_SIGNATURE = b"PK\x01\x02"
_LOCAL_SIGNATURE = b"PK\x03\x04"
_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate"}
_CHUNK = 64 * 1024


def check_archive(data: bytes, limits: ModelLimits, name: str = "model") -> str | None:
    """The ``size`` check of a skops file's zip archive, in constant memory.

    Raises ModelRefused("size") when the archive has more than
    ``limits.max_members`` members, a member compressed other than stored or
    deflate (their unpacked size is not bounded while reading), declares
    more than ``limits.max_bytes`` unpacked in all, or inflates past the size
    it declares. Returns why the archive cannot be read (not a zip,
    corrupt, CRC) for the ``load`` check to refuse, or None.
    """
    # each directory entry the zip reader parses starts with this signature: its
    # count bounds the entries before a reader builds one object per entry
    entries = data.count(_CD_SIGNATURE)
    if entries > limits.max_members:
        raise ModelRefused(
            "size", f"{name}: {entries} zip directory entries or more, cap {limits.max_members}"
        )
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
    except Exception as e:  # BadZipFile, struct/Unicode/Value errors on hostile bytes
        return f"not a readable zip archive ({type(e).__name__}: {e})"
    if len(infos) > limits.max_members:
        raise ModelRefused("size", f"{name}: {len(infos)} members, cap {limits.max_members}")
    total = 0
    for info in infos:
        if info.compress_type not in _METHODS:
            raise ModelRefused(
                "size", f"{name}: member {info.filename!r} uses zip method "
                f"{info.compress_type} (allowed: stored, deflate)"
            )
        total += info.file_size
    if total > limits.max_bytes:
        raise ModelRefused(
            "size", f"{name}: {len(infos)} members declare {total} bytes unpacked, "
            f"cap {limits.max_bytes}"
        )
    for info in infos:
        problem = _inflates_as_declared(data, info, name)
        if problem is not None:
            return problem
    return None


def _inflates_as_declared(data: bytes, info: zipfile.ZipInfo, name: str) -> str | None:
    """Inflate one member in chunks, refusing (``size``) as soon as it passes its
    declared size; returns a read problem (corrupt, CRC) or None."""
    off = info.header_offset
    head = data[off:off + 30]
    if len(head) != 30 or head[:4] != _LOCAL_SIGNATURE:
        return f"member {info.filename!r}: no local header at {off}"
    if info.flag_bits & 0x1:
        return f"member {info.filename!r}: encrypted"
    n_name, n_extra = struct.unpack("<HH", head[26:30])
    start = off + 30 + n_name + n_extra
    comp = memoryview(data)[start:start + info.compress_size]
    if len(comp) != info.compress_size:
        return f"member {info.filename!r}: data runs past the end of the file"
    crc, out = 0, 0
    if info.compress_type == zipfile.ZIP_STORED:
        for i in range(0, len(comp), _CHUNK):
            crc = zlib.crc32(comp[i:i + _CHUNK], crc)
        out = len(comp)
        ended = True
    else:
        dec = zlib.decompressobj(-15)
        pos = 0
        try:
            while not dec.eof:
                if dec.unconsumed_tail:
                    chunk = dec.decompress(dec.unconsumed_tail, _CHUNK)
                elif pos < len(comp):
                    chunk = dec.decompress(comp[pos:pos + _CHUNK], _CHUNK)
                    pos += _CHUNK
                else:
                    break
                out += len(chunk)
                if out > info.file_size:
                    raise ModelRefused(
                        "size", f"{name}: member {info.filename!r} inflates past the "
                        f"{info.file_size} bytes it declares"
                    )
                crc = zlib.crc32(chunk, crc)
        except zlib.error as e:
            return f"member {info.filename!r}: corrupt deflate data ({e})"
        ended = dec.eof
    if not ended or out != info.file_size:
        return f"member {info.filename!r}: {out} bytes unpacked, declares {info.file_size}"
    if crc != info.CRC:
        return f"member {info.filename!r}: CRC mismatch"
    return None


def _qualname(obj: Any) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def estimator_problem(est: Any, feature_length: int) -> str | None:
    """Why ``est`` is not a fitted forest of the trainer's (None when it is one).

    Allowed: exactly ``ALLOWED_ESTIMATOR`` whose template and every tree are
    exactly ``ALLOWED_TREE``, fitted on ``feature_length`` features for the
    two classes [0, 1] with one output. A foreign classifier of the right
    width (a LogisticRegression, a RandomForest, a pipeline) is refused.
    """
    if _qualname(est) != ALLOWED_ESTIMATOR:
        return f"a {_qualname(est)}; allowed: {ALLOWED_ESTIMATOR}"
    classes = getattr(est, "classes_", None)
    if (
        classes is None
        or np.asarray(classes).tolist() != [0, 1]
        or getattr(est, "n_features_in_", None) != feature_length
        or getattr(est, "n_outputs_", None) != 1
    ):
        return (
            f"expected a fitted forest of classes [0, 1] on {feature_length} features, got "
            f"classes={classes} n_features_in_={getattr(est, 'n_features_in_', None)} "
            f"n_outputs_={getattr(est, 'n_outputs_', None)}"
        )
    trees = getattr(est, "estimators_", None)
    if not isinstance(trees, list) or not trees or len(trees) != est.n_estimators:
        return f"expected {est.n_estimators} fitted trees, got {type(trees).__name__}"
    for what, t in (("template", getattr(est, "estimator_", None)), ("tree", trees[0])):
        if _qualname(t) != ALLOWED_TREE:
            return f"{what} is a {_qualname(t)}; allowed: {ALLOWED_TREE}"
    for i, t in enumerate(trees):
        tree = getattr(t, "tree_", None)
        if (
            _qualname(t) != ALLOWED_TREE
            or _qualname(tree) not in TRUSTED_TYPES
            or tree.n_features != feature_length
            or tree.n_outputs != 1
            or np.asarray(tree.n_classes).tolist() != [2]
        ):
            return f"tree {i} is not a fitted {ALLOWED_TREE} on {feature_length} features"
    return None


class ModelWatcher:
    """Watches ``models_dir`` and swaps validated new models into ``slot``.

    ``poll()`` is cheap (reads the small manifests); when ``current.json``
    names a version newer than the one serving (and not refused before), it
    starts a load in the worker thread and returns its Future (resolving to
    the LoadedModel, or None when refused); otherwise None. When
    ``current.json`` is missing, unreadable or names a refused model, the
    load falls back to the other published files newer than the one serving
    (each with the manifest beside it, newest first, at most
    ``MAX_FALLBACK``), serves the newest that passes every check and logs
    each it skipped and why. ``refresh()`` polls and waits (for an executor
    thread of the daemon: the daemon calls it before READY, so a restart
    serves the newest valid model at once). ``start(period)`` polls from a
    background thread instead.

    ``last_refusal`` is the last refusal of a model ``current.json`` named;
    ``skipped`` maps each fallback candidate refused to its refusal.
    """

    def __init__(
        self,
        models_dir: str | Path,
        schema_version: int,
        feature_length: int,
        slot: ModelSlot | None = None,
        limits: ModelLimits | None = None,
    ) -> None:
        if int(feature_length) <= 0:
            raise ValueError(f"ModelWatcher: expected feature_length > 0, got {feature_length}")
        self.models_dir = Path(models_dir)
        self.schema_version = int(schema_version)
        self.feature_length = int(feature_length)
        self.slot = slot or ModelSlot()
        self.limits = limits or ModelLimits()
        self.last_refusal: ModelRefused | None = None
        self.skipped: dict[str, ModelRefused] = {}
        self._refused: set[tuple[int, str]] = set()
        self._pending: Future | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="model-load")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def current(self) -> LoadedModel | None:
        return self.slot.current()

    def _serving_version(self) -> int:
        cur = self.slot.current()
        return -1 if cur is None else cur.version

    def poll(self) -> Future | None:
        """Start loading the manifest's model if it is new (or falling back when
        ``current.json`` gives nothing usable); its Future, or None."""
        with self._lock:
            if self._pending is not None and not self._pending.done():
                return self._pending
            serving = self._serving_version()
            why: ModelRefused | None = None
            try:
                man = read_manifest(self.models_dir)
            except ManifestError as e:
                man = None
                if (self.models_dir / MANIFEST_NAME).exists():
                    why = ModelRefused("manifest", str(e))
                    self._refuse(why, (-1, str(e)))
                else:
                    why = ModelRefused("manifest", f"no {MANIFEST_NAME}")
            if man is not None:
                key = (int(man["model_version"]), str(man["sha256"]))
                if key not in self._refused:
                    if key[0] <= serving:
                        return None                 # current.json's model (or older) serves
                    self._pending = self._pool.submit(self._load, man, key)
                    return self._pending
                why = ModelRefused("manifest", f"{MANIFEST_NAME} names refused version {key[0]}")
            candidates = self._candidates(serving)
            if not candidates:
                return None
            self._pending = self._pool.submit(self._fallback, candidates, why)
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
        log.warning(
            "model_refused",
            check=err.check,
            detail=err.detail,
            model_version=key[0],
            serving_version=None if self.slot.current() is None else self.slot.current().version,
        )

    def _skip(self, name: str, err: ModelRefused, key: tuple[int, str]) -> None:
        self._refused.add(key)
        self.skipped[name] = err
        log.warning("model_skipped", file=name, check=err.check, detail=err.detail,
                    model_version=key[0])

    def _candidates(self, serving: int) -> list[tuple[dict, tuple[int, str]]]:
        """Published files newer than ``serving`` not refused before, newest first,
        with the manifests beside them (one beside a file that is unreadable is
        skipped once, here)."""
        out = []
        for v in sorted(sidecar_versions(self.models_dir), reverse=True)[:MAX_FALLBACK]:
            if v <= serving:
                break
            try:
                man = read_sidecar(self.models_dir, v)
            except ManifestError as e:
                key = (v, f"manifest: {e}")
                if key not in self._refused:
                    self._skip(f"model-{v:06d}.json", ModelRefused("manifest", str(e)), key)
                continue
            key = (v, str(man["sha256"]))
            if key not in self._refused:
                out.append((man, key))
        return out

    def _load(self, man: dict, key: tuple[int, str]) -> LoadedModel | None:
        try:
            model = validate(self.models_dir, self.schema_version, self.feature_length, man,
                             self.limits)
        except ModelRefused as e:
            with self._lock:
                self._refuse(e, key)
                candidates = self._candidates(self._serving_version())
            return self._fallback(candidates, e) if candidates else None
        return self._swap(model, man)

    def _fallback(
        self, candidates: list[tuple[dict, tuple[int, str]]], why: ModelRefused | None
    ) -> LoadedModel | None:
        """Serve the newest candidate that passes every check; None if none does."""
        tried = []
        for man, key in candidates:
            try:
                model = validate(self.models_dir, self.schema_version, self.feature_length,
                                 man, self.limits)
            except ModelRefused as e:
                with self._lock:
                    self._skip(man["model_file"], e, key)
                tried.append({"file": man["model_file"], "check": e.check})
                continue
            log.warning("model_fallback", model_version=model.version, file=man["model_file"],
                        reason=None if why is None else str(why), skipped=tried)
            return self._swap(model, man)
        log.warning("model_fallback_found_none", reason=None if why is None else str(why),
                    skipped=tried)
        return None

    def _swap(self, model: LoadedModel, man: dict) -> LoadedModel:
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
