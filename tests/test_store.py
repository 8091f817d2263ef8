"""Attempt store: durability under SIGKILL, WAL readers, schema versions."""

from __future__ import annotations

import hashlib
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from zenpickd.learning import store as st
from zenpickd.learning.store import Attempt, AttemptStore, StoreSchemaError

REPO = Path(__file__).resolve().parents[1]


def make_attempt(i: int, f: int = 16, schema: int = 1, label: int | None = None) -> Attempt:
    rng = np.random.default_rng(i)
    return Attempt(
        x=0.1 * i, y=0.2, z=0.05, angle=0.3, opening=0.04, extra_opening=0.01,
        features=rng.standard_normal(f).astype(np.float32),
        schema_version=schema,
        label=(i % 2) if label is None else label,
        slices=rng.uniform(0, 0.2, (3, 80, 39)).astype(np.float32),
        score=0.5, model_version=3, clock_time=float(i),
        timings={"approach": 0.4, "lift": 0.3}, extra={"note": "t"},
    )


def test_round_trip_features_labels_and_slices(tmp_path):
    with AttemptStore(tmp_path / "a.db") as s:
        atts = [make_attempt(i) for i in range(7)]
        ids = [s.record(a) for a in atts]
        assert ids == list(range(1, 8))
        x, y, got_ids = s.load_training(1)
        np.testing.assert_array_equal(x, np.stack([a.features for a in atts]))
        assert x.dtype == np.float32 and y.dtype == np.int8
        np.testing.assert_array_equal(y, [a.label for a in atts])
        np.testing.assert_array_equal(got_ids, ids)
        sl = s.load_slices(3)
        # float16 storage: half an ulp, 2^-11 relative (plus subnormals near zero)
        np.testing.assert_allclose(sl, atts[2].slices, rtol=2**-11, atol=2**-25)
        assert s.count() == 7 and s.max_id() == 7 and s.count_since(4) == 3
        np.testing.assert_array_equal(s.recent_labels(3), [0, 1, 0])
        summ = s.summary()
        assert summ["count"] == 7 and summ["successes"] == 3 and summ["failures"] == 4
        assert summ["per_feature_schema"] == {1: {"count": 7, "feature_length": 16}}


def test_load_training_returns_only_the_asked_schema(tmp_path):
    with AttemptStore(tmp_path / "a.db") as s:
        s.record(make_attempt(0, f=16, schema=1))
        s.record(make_attempt(1, f=24, schema=2))
        s.record(make_attempt(2, f=16, schema=1))
        x, _, ids = s.load_training(1)
        assert x.shape == (2, 16) and list(ids) == [1, 3]
        x2, _, ids2 = s.load_training(2)
        assert x2.shape == (1, 24) and list(ids2) == [2]
        x3, y3, _ = s.load_training(9)
        assert x3.shape == (0, 0) and y3.shape == (0,)


@pytest.mark.parametrize(
    "change, word",
    [
        ({"features": np.zeros((2, 3), np.float32)}, "features"),
        ({"features": np.array([1.0, np.nan], np.float32)}, "finite"),
        ({"label": 2}, "label"),
        ({"label_source": "guess"}, "label_source"),
    ],
)
def test_bad_attempts_are_refused_naming_the_field(tmp_path, change, word):
    a = make_attempt(0)
    for k, v in change.items():
        setattr(a, k, v)
    with AttemptStore(tmp_path / "a.db") as s:
        with pytest.raises(ValueError, match=word):
            s.record(a)
        assert s.count() == 0


def test_store_is_wal_with_full_sync(tmp_path):
    with AttemptStore(tmp_path / "a.db") as s:
        assert s._con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert s._con.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert s._con.execute("PRAGMA user_version").fetchone()[0] == st.SCHEMA_VERSION


def test_reader_holding_a_read_transaction_does_not_block_the_writer(tmp_path):
    path = tmp_path / "a.db"
    w = AttemptStore(path)
    w.record(make_attempt(0))
    r = AttemptStore(path, readonly=True)
    r._con.execute("BEGIN")
    assert r._con.execute("SELECT COUNT(*) FROM attempts").fetchone()[0] == 1  # snapshot taken
    # the writer commits while the reader's transaction is open (busy_timeout would
    # otherwise make it wait seconds; set it to zero so any block raises at once)
    w._con.execute("PRAGMA busy_timeout = 0")
    for i in range(1, 5):
        w.record(make_attempt(i))
    assert w.count() == 5
    # the reader still sees its snapshot, then the new rows after its transaction ends
    assert r._con.execute("SELECT COUNT(*) FROM attempts").fetchone()[0] == 1
    r._con.execute("COMMIT")
    assert r.count() == 5
    with pytest.raises(st.StoreError, match="read-only"):
        r.record(make_attempt(9))
    r.close()
    w.close()


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_newer_schema_is_refused_and_left_unmodified(tmp_path):
    path = tmp_path / "a.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE attempts (id INTEGER PRIMARY KEY, future_column TEXT)")
    con.execute(f"PRAGMA user_version = {st.SCHEMA_VERSION + 3}")
    con.commit()
    con.close()
    before = _sha(path)
    for readonly in (False, True):
        with pytest.raises(StoreSchemaError) as e:
            AttemptStore(path, readonly=readonly)
        assert str(st.SCHEMA_VERSION + 3) in str(e.value) and str(st.SCHEMA_VERSION) in str(e.value)
    assert _sha(path) == before
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # not switched to WAL
    con.close()


def test_migration_from_version_1_keeps_rows_and_adds_columns(tmp_path):
    path = tmp_path / "a.db"
    con = sqlite3.connect(path, isolation_level=None)
    for sql in st.MIGRATIONS[0]:
        con.execute(sql)
    con.execute("PRAGMA user_version = 1")
    feats = np.arange(5, dtype="<f4")
    slices, shape = st._encode_slices(np.full((3, 4, 2), 0.125, np.float32))
    con.execute(
        "INSERT INTO attempts (wall_time, clock_time, x, y, z, angle, opening, extra,"
        " schema_version, feature_length, features, slices, slices_shape, label)"
        " VALUES (1, 2, 0, 0, 0, 0, 0.04, 0, 1, 5, ?, ?, ?, 1)",
        (feats.tobytes(), slices, shape),
    )
    con.close()
    with AttemptStore(path) as s:
        assert s._con.execute("PRAGMA user_version").fetchone()[0] == st.SCHEMA_VERSION
        x, y, _ = s.load_training(1)
        np.testing.assert_array_equal(x[0], feats)
        assert list(y) == [1]
        src, dt = s._con.execute("SELECT label_source, slices_dtype FROM attempts").fetchone()
        assert (src, dt) == ("opening_sensor", "float16")
        np.testing.assert_array_equal(s.load_slices(1), np.full((3, 4, 2), 0.125))
        s.record(make_attempt(1, f=5))
        assert s.count() == 2


def test_failed_migration_rolls_back_entirely(tmp_path, monkeypatch):
    path = tmp_path / "a.db"
    con = sqlite3.connect(path, isolation_level=None)
    for sql in st.MIGRATIONS[0]:
        con.execute(sql)
    con.execute("PRAGMA user_version = 1")
    con.close()
    broken = (st.MIGRATIONS[0], (*st.MIGRATIONS[1][:2], "THIS IS NOT SQL"))
    monkeypatch.setattr(st, "MIGRATIONS", broken)
    with pytest.raises(sqlite3.OperationalError):
        AttemptStore(path)
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA user_version").fetchone()[0] == 1
    cols = [r[1] for r in con.execute("PRAGMA table_info(attempts)")]
    assert "label_source" not in cols
    con.close()


WRITER = r"""
import sys
import numpy as np
from zenpickd.learning.store import Attempt, AttemptStore
s = AttemptStore(sys.argv[1])
print("ready", flush=True)
rng = np.random.default_rng(int(sys.argv[2]))
while True:
    a = Attempt(x=0.0, y=0.0, z=0.0, angle=0.0, opening=0.04, extra_opening=0.0,
                features=rng.standard_normal(64).astype(np.float32), schema_version=1,
                label=int(rng.integers(2)),
                slices=rng.uniform(0, 0.2, (3, 80, 39)).astype(np.float32))
    i = s.record(a)
    sys.stdout.write(f"{i}\n")
    sys.stdout.flush()
"""


def test_sigkill_of_the_writer_loses_no_acknowledged_attempt(tmp_path):
    path = tmp_path / "a.db"
    rnd = random.Random(4)
    acked: set[int] = set()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for k in range(20):
        p = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path), str(k)],
            stdout=subprocess.PIPE, env=env, cwd=REPO,
        )
        assert p.stdout.readline().strip() == b"ready"
        time.sleep(rnd.uniform(0.0, 0.06))
        p.send_signal(signal.SIGKILL)
        out = p.stdout.read()
        p.wait()
        p.stdout.close()
        lines = out.split(b"\n")
        acked.update(int(x) for x in lines[:-1])  # the last piece may be unterminated
    assert len(acked) > 20
    con = sqlite3.connect(path)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    present = {r[0] for r in con.execute("SELECT id FROM attempts")}
    con.close()
    assert acked <= present
    with AttemptStore(path, readonly=True) as r:
        x, _, ids = r.load_training(1)
        assert x.shape == (len(present), 64) and np.all(np.isfinite(x))
        assert set(ids.tolist()) == present
