"""Durable store of pick attempts: SQLite in WAL mode, one row per attempt.

An attempt is acknowledged only when ``AttemptStore.record`` returns, which
is after COMMIT with ``synchronous=FULL``: the row survives a SIGKILL of the
daemon and a power loss of the cell controller. Readers (the trainer) open
read-only connections; in WAL mode a reader never blocks the writer and the
writer never blocks a reader.

The schema is versioned with ``PRAGMA user_version`` and upgraded by
``MIGRATIONS`` (applied in order, in one transaction). A database written by
a newer schema is refused unmodified.
"""

from __future__ import annotations

import json
import sqlite3
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: Label values stored in ``attempts.label``.
FAILURE = 0
SUCCESS = 1

#: Label sources known so far (free text in the database; validated here).
LABEL_SOURCES = ("opening_sensor", "operator", "replay")

#: Schema steps; ``MIGRATIONS[k]`` upgrades a database from user_version k to k+1.
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (  # 0 -> 1: the attempts table
        """
        CREATE TABLE attempts (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            wall_time REAL NOT NULL,
            clock_time REAL NOT NULL,
            x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
            angle REAL NOT NULL, opening REAL NOT NULL, extra REAL NOT NULL,
            schema_version INTEGER NOT NULL,
            feature_length INTEGER NOT NULL,
            features BLOB NOT NULL,
            slices BLOB,
            slices_shape TEXT,
            score REAL,
            model_version INTEGER,
            label INTEGER NOT NULL CHECK (label IN (0, 1)),
            timings TEXT NOT NULL DEFAULT '{}',
            extra_json TEXT NOT NULL DEFAULT '{}'
        )
        """,
    ),
    (  # 1 -> 2: where the label came from; index for per-schema training loads
        "ALTER TABLE attempts ADD COLUMN label_source TEXT NOT NULL DEFAULT 'opening_sensor'",
        "ALTER TABLE attempts ADD COLUMN slices_dtype TEXT",
        "UPDATE attempts SET slices_dtype = 'float16' WHERE slices IS NOT NULL",
        "CREATE INDEX attempts_schema ON attempts (schema_version, id)",
    ),
    (  # 2 -> 3: the unknown flags beside the raw slices (to re-featurise with them)
        "ALTER TABLE attempts ADD COLUMN unknown_slices BLOB",
    ),
)

#: The schema version this code writes.
SCHEMA_VERSION = len(MIGRATIONS)

#: Dtype raw heightmap slices are stored in (before zlib): float16 keeps
#: 0.06 mm at 0.1 m relative height, far below the 5 mm cell and the
#: camera's depth quantisation, at half the bytes of float32.
SLICES_DTYPE = "float16"

BUSY_TIMEOUT_MS = 5000


class StoreError(Exception):
    """The attempt store cannot be used as asked; the message says why."""


class StoreSchemaError(StoreError):
    """The database was written by a schema this code does not know."""


@dataclass
class Attempt:
    """One pick attempt as the picking side records it.

    Handle in gantry coordinates (m, rad); ``features`` (F,) float32 of
    feature-schema ``schema_version``; ``slices`` the raw heightmap slices
    (e.g. (3, 80, 39), m relative to the handle height) or None;
    ``unknown_slices`` the unknown flags of those cells (same shape, 0/1) or
    None (stored only with ``slices``); ``score``
    and ``model_version`` at decision time (None when stage 1 chose);
    ``label`` SUCCESS/FAILURE; ``timings`` per phase (s); ``extra`` free JSON.
    """

    x: float
    y: float
    z: float
    angle: float
    opening: float
    extra_opening: float
    features: np.ndarray
    schema_version: int
    label: int
    label_source: str = "opening_sensor"
    slices: np.ndarray | None = None
    unknown_slices: np.ndarray | None = None
    score: float | None = None
    model_version: int | None = None
    clock_time: float = 0.0
    wall_time: float | None = None
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def _connect(path: Path, readonly: bool) -> sqlite3.Connection:
    if readonly:
        uri = f"file:{path.as_posix()}?mode=ro"
        con = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
    else:
        con = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
    con.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    return con


def _migrate(con: sqlite3.Connection, path: Path) -> None:
    """Bring the schema to SCHEMA_VERSION in one transaction; refuse newer ones."""
    con.execute("BEGIN IMMEDIATE")
    try:
        have = con.execute("PRAGMA user_version").fetchone()[0]
        if have > SCHEMA_VERSION:
            raise StoreSchemaError(
                f"attempt store {path}: database schema version {have} is newer than "
                f"this code's {SCHEMA_VERSION}; refusing to open it (it was not modified)"
            )
        for step in MIGRATIONS[have:]:
            for sql in step:
                con.execute(sql)
        if have < SCHEMA_VERSION:
            con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise


def _encode_slices(slices: np.ndarray) -> tuple[bytes, str]:
    a = np.ascontiguousarray(slices, dtype=SLICES_DTYPE)
    return zlib.compress(a.tobytes(), 6), ",".join(str(d) for d in a.shape)


def _encode_flags(flags: np.ndarray) -> bytes:
    return zlib.compress(np.packbits(np.asarray(flags, dtype=bool).ravel()).tobytes(), 6)


def decode_flags(blob: bytes, shape: str) -> np.ndarray:
    """Unknown flags back from their stored form, uint8 0/1 of ``shape``."""
    dims = tuple(int(d) for d in shape.split(","))
    n = int(np.prod(dims))
    bits = np.unpackbits(np.frombuffer(zlib.decompress(blob), np.uint8), count=n)
    return bits.reshape(dims)


def decode_slices(blob: bytes, shape: str, dtype: str = SLICES_DTYPE) -> np.ndarray:
    """Raw heightmap slices back from their stored form, as float32."""
    dims = tuple(int(d) for d in shape.split(","))
    return np.frombuffer(zlib.decompress(blob), dtype=dtype).reshape(dims).astype(np.float32)


class AttemptStore:
    """The attempts database at ``path`` (created with its directory if absent).

    ``readonly=True`` opens an existing database for reading only (the
    trainer); it never creates, migrates or writes.
    """

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        if readonly:
            if not self.path.exists():
                raise StoreError(f"attempt store {self.path}: no such database")
            self._con = _connect(self.path, readonly=True)
            try:
                have = self._con.execute("PRAGMA user_version").fetchone()[0]
                if have != SCHEMA_VERSION:
                    raise StoreSchemaError(
                        f"attempt store {self.path}: database schema version {have}, "
                        f"this code reads version {SCHEMA_VERSION}"
                    )
            except BaseException:
                self._con.close()
                raise
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._con = _connect(self.path, readonly=False)
        try:
            # Check the version before anything writes (journal_mode=WAL writes the header).
            have = self._con.execute("PRAGMA user_version").fetchone()[0]
            if have > SCHEMA_VERSION:
                raise StoreSchemaError(
                    f"attempt store {self.path}: database schema version {have} is newer "
                    f"than this code's {SCHEMA_VERSION}; refusing to open it "
                    "(it was not modified)"
                )
            mode = self._con.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise StoreError(f"attempt store {self.path}: cannot enter WAL mode (got {mode})")
            self._con.execute("PRAGMA synchronous = FULL")
            self._con.execute("PRAGMA foreign_keys = ON")
            _migrate(self._con, self.path)
        except BaseException:
            self._con.close()
            raise

    # -- writing ---------------------------------------------------------------

    def record(self, attempt: Attempt) -> int:
        """Store one attempt; returns its id only after COMMIT (the acknowledgement)."""
        if self.readonly:
            raise StoreError(f"attempt store {self.path}: opened read-only, cannot record")
        a = attempt
        feats = np.asarray(a.features)
        if feats.ndim != 1 or feats.shape[0] == 0:
            raise ValueError(f"Attempt.features: expected shape (F,) with F > 0, got {feats.shape}")
        feats = np.ascontiguousarray(feats, dtype="<f4")
        if not np.all(np.isfinite(feats)):
            raise ValueError("Attempt.features: expected finite values, got NaN or inf")
        if a.label not in (SUCCESS, FAILURE):
            raise ValueError(f"Attempt.label: expected 0 (failure) or 1 (success), got {a.label!r}")
        if a.label_source not in LABEL_SOURCES:
            raise ValueError(
                f"Attempt.label_source: expected one of {LABEL_SOURCES}, got {a.label_source!r}"
            )
        if int(a.schema_version) < 0:
            raise ValueError(f"Attempt.schema_version: expected >= 0, got {a.schema_version}")
        slices_blob = slices_shape = slices_dtype = unknown_blob = None
        if a.slices is not None:
            slices_blob, slices_shape = _encode_slices(a.slices)
            slices_dtype = SLICES_DTYPE
            if a.unknown_slices is not None:
                if np.shape(a.unknown_slices) != np.shape(a.slices):
                    raise ValueError(f"Attempt.unknown_slices: expected the slices' shape "
                                     f"{np.shape(a.slices)}, got {np.shape(a.unknown_slices)}")
                unknown_blob = _encode_flags(a.unknown_slices)
        row = (
            time.time() if a.wall_time is None else float(a.wall_time),
            float(a.clock_time),
            float(a.x), float(a.y), float(a.z),
            float(a.angle), float(a.opening), float(a.extra_opening),
            int(a.schema_version), int(feats.shape[0]), feats.tobytes(),
            slices_blob, slices_shape, slices_dtype,
            None if a.score is None else float(a.score),
            None if a.model_version is None else int(a.model_version),
            int(a.label), a.label_source,
            json.dumps(a.timings), json.dumps(a.extra), unknown_blob,
        )
        cur = self._con.execute(
            "INSERT INTO attempts (wall_time, clock_time, x, y, z, angle, opening, extra,"
            " schema_version, feature_length, features, slices, slices_shape, slices_dtype,"
            " score, model_version, label, label_source, timings, extra_json, unknown_slices)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            row,
        )  # autocommit: the INSERT is its own transaction, committed when execute returns
        return int(cur.lastrowid)

    # -- reading ---------------------------------------------------------------

    def count(self) -> int:
        """Number of stored attempts."""
        return int(self._con.execute("SELECT COUNT(*) FROM attempts").fetchone()[0])

    def count_since(self, attempt_id: int) -> int:
        """Number of attempts with id greater than ``attempt_id``."""
        q = "SELECT COUNT(*) FROM attempts WHERE id > ?"
        return int(self._con.execute(q, (int(attempt_id),)).fetchone()[0])

    def max_id(self) -> int:
        """Largest attempt id (0 when empty)."""
        return int(self._con.execute("SELECT COALESCE(MAX(id), 0) FROM attempts").fetchone()[0])

    def load_training(
        self, schema_version: int, max_id: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Training data of one feature schema: X (n, F) float32, y (n,) int8, ids (n,) int64.

        Only rows written with ``schema_version`` are returned (in id order),
        up to ``max_id`` when given. Empty: X has shape (0, 0).
        """
        q = "SELECT id, label, feature_length, features FROM attempts WHERE schema_version = ?"
        args: list[int] = [int(schema_version)]
        if max_id is not None:
            q += " AND id <= ?"
            args.append(int(max_id))
        rows = self._con.execute(q + " ORDER BY id", args).fetchall()
        if not rows:
            return np.zeros((0, 0), np.float32), np.zeros(0, np.int8), np.zeros(0, np.int64)
        lengths = {r[2] for r in rows}
        if len(lengths) != 1:
            raise StoreError(
                f"attempt store {self.path}: schema version {schema_version} has rows of "
                f"feature lengths {sorted(lengths)}; expected one length"
            )
        (f,) = lengths
        ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
        y = np.fromiter((r[1] for r in rows), np.int8, len(rows))
        x = np.frombuffer(b"".join(r[3] for r in rows), dtype="<f4").reshape(len(rows), f)
        return x.astype(np.float32, copy=True), y, ids

    def load_other_schemas(self, schema_version: int, after_id: int = 0,
                           max_id: int | None = None) -> list[dict[str, Any]]:
        """Attempts of every schema but ``schema_version`` with id in (after_id, max_id],
        in id order, for re-featurising: dicts of id, label, opening, extra, z,
        slices ((3, R, K) float32 or None), unknown ((3, R, K) uint8 or None)."""
        q = ("SELECT id, label, opening, extra, z, slices, slices_shape, slices_dtype,"
             " unknown_slices FROM attempts WHERE schema_version != ? AND id > ?")
        args: list[int] = [int(schema_version), int(after_id)]
        if max_id is not None:
            q += " AND id <= ?"
            args.append(int(max_id))
        out = []
        for r in self._con.execute(q + " ORDER BY id", args):
            sl = None if r[5] is None else decode_slices(r[5], r[6], r[7] or SLICES_DTYPE)
            unk = None if r[8] is None or r[5] is None else decode_flags(r[8], r[6])
            out.append({"id": int(r[0]), "label": int(r[1]), "opening": float(r[2]),
                        "extra": float(r[3]), "z": float(r[4]), "slices": sl, "unknown": unk})
        return out

    def load_unknown_slices(self, attempt_id: int) -> np.ndarray | None:
        """The unknown flags of one attempt's raw slices (None if not stored)."""
        r = self._con.execute("SELECT unknown_slices, slices_shape FROM attempts WHERE id = ?",
                              (int(attempt_id),)).fetchone()
        if r is None:
            raise KeyError(f"attempt store {self.path}: no attempt {attempt_id}")
        return None if r[0] is None else decode_flags(r[0], r[1])

    def load_slices(self, attempt_id: int) -> np.ndarray | None:
        """The raw heightmap slices of one attempt as float32 (None if not stored)."""
        r = self._con.execute(
            "SELECT slices, slices_shape, slices_dtype FROM attempts WHERE id = ?",
            (int(attempt_id),),
        ).fetchone()
        if r is None:
            raise KeyError(f"attempt store {self.path}: no attempt {attempt_id}")
        if r[0] is None:
            return None
        return decode_slices(r[0], r[1], r[2] or SLICES_DTYPE)

    def recent_labels(self, n: int) -> np.ndarray:
        """Labels of the last ``n`` attempts, oldest first, (<= n,) int8."""
        rows = self._con.execute(
            "SELECT label FROM (SELECT id, label FROM attempts ORDER BY id DESC LIMIT ?)"
            " ORDER BY id",
            (int(n),),
        ).fetchall()
        return np.array([r[0] for r in rows], dtype=np.int8)

    def summary(self) -> dict[str, Any]:
        """Counts for status displays: totals, successes, per schema, last 25 success rate."""
        n, pos, first, last = self._con.execute(
            "SELECT COUNT(*), COALESCE(SUM(label), 0), MIN(wall_time), MAX(wall_time)"
            " FROM attempts"
        ).fetchone()
        per_schema = {
            int(v): {"count": int(c), "feature_length": int(f)}
            for v, c, f in self._con.execute(
                "SELECT schema_version, COUNT(*), MAX(feature_length) FROM attempts"
                " GROUP BY schema_version"
            )
        }
        recent = self.recent_labels(25)
        return {
            "path": str(self.path),
            "store_schema_version": SCHEMA_VERSION,
            "count": int(n),
            "successes": int(pos),
            "failures": int(n) - int(pos),
            "max_id": self.max_id(),
            "first_wall_time": first,
            "last_wall_time": last,
            "per_feature_schema": per_schema,
            "success_rate_last_25": float(recent.mean()) if recent.size else None,
        }

    def close(self) -> None:
        """Close the connection (a writer checkpoints the WAL on the way)."""
        self._con.close()

    def __enter__(self) -> AttemptStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
