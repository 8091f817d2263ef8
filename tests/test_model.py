"""Model files and hot-swap: atomic publish, trusted types, every refusal check, size
caps, the estimator allow-list, fallback from a bad current.json, pruning."""

from __future__ import annotations

import asyncio
import bz2
import gc
import hashlib
import io
import json
import os
import pickle
import struct
import threading
import time
import tracemalloc
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import skops.io as sio
from sklearn.ensemble import RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.tree import DecisionTreeClassifier
from structlog.testing import capture_logs

from zenpickd.learning import publish as pub
from zenpickd.learning.forest import make_forest
from zenpickd.learning.model import (
    ALLOWED_ESTIMATOR,
    ALLOWED_TREE,
    ModelLimits,
    ModelRefused,
    ModelSlot,
    ModelWatcher,
    canary_vectors,
    estimator_problem,
    validate,
)

F = 12
SCHEMA = 3


def separable(n: int = 200, f: int = F, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, (n, f)).astype(np.float32)
    y = (x[:, 0] + 0.5 * x[:, 1] > 0.75).astype(np.int8)
    return x, y


def fitted(n: int = 200, f: int = F, seed: int = 0):
    x, y = separable(n, f, seed)
    forest = make_forest(n, seed=seed, n_estimators=10, n_jobs=1, oob_score=False)
    return forest.fit(x, y), x, y


def fields(f: int = F, schema: int = SCHEMA) -> dict:
    return {"feature_schema_version": schema, "feature_length": f,
            "sample_count": 200, "positives": 90, "oob_score": 0.9}


def put(d: Path, model, **over) -> dict:
    man, _ = pub.publish(d, model, {**fields(), **over})
    return man


def test_trusted_types_are_exactly_what_a_forest_needs():
    m, _, _ = fitted()
    assert sorted(sio.get_untrusted_types(data=sio.dumps(m))) == sorted(pub.TRUSTED_TYPES)


def test_publish_then_watch_loads_and_scores(tmp_path):
    m, x, y = fitted()
    man = put(tmp_path, m)
    assert man["model_version"] == 1 and (tmp_path / "current.json").exists()
    assert man["sha256"] == hashlib.sha256((tmp_path / man["model_file"]).read_bytes()).hexdigest()
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.current() is None
    assert w.refresh() is True and w.refresh() is False  # nothing new the second time
    cur = w.current()
    assert cur.version == 1 and cur.manifest["sample_count"] == 200
    s = cur.score(x)
    assert s.shape == (len(x),) and s.min() >= 0 and s.max() <= 1
    np.testing.assert_allclose(s, m.predict_proba(x)[:, 1])
    assert s[y == 1].mean() > s[y == 0].mean() + 0.5
    assert 0 <= cur.age(time.time()) < 60
    with pytest.raises(ValueError, match=r"\(N, 12\)"):
        cur.score(x[:, :5])
    w.stop()


def test_versions_grow_and_old_files_are_pruned(tmp_path):
    """Versions grow past any file named like a model; the keep slots go to the
    trainer's own files only (an orphan without its manifest is set aside)."""
    m, _, _ = fitted()
    for _ in range(4):
        put(tmp_path, m)
    (tmp_path / pub.model_file_name(9)).write_bytes(b"orphan from a killed trainer")
    man, _ = pub.publish(tmp_path, m, fields(), keep=2)
    assert man["model_version"] == 10
    assert pub.model_versions(tmp_path) == [4, 10]
    assert pub.sidecar_versions(tmp_path) == [4, 10]
    assert (tmp_path / "set-aside" / pub.model_file_name(9)).read_bytes().startswith(b"orphan")


def _bad_model(tmp_path: Path, kind: str) -> str:
    """Publish v1 (good), then make current.json point at a bad v2; the check expected."""
    m, _, _ = fitted()
    good = put(tmp_path, m)
    name = pub.model_file_name(2)
    data = sio.dumps(m)
    man = dict(good, model_file=name, model_version=2)
    check = "load"
    if kind == "corrupt":  # bytes flipped in the middle; manifest checksum matches
        b = bytearray(data)
        b[len(b) // 3 : len(b) // 3 + 64] = bytes(64)
        data = bytes(b)
    elif kind == "truncated":
        data = data[: len(data) // 2]
    elif kind == "checksum":
        check = "checksum"
    elif kind == "schema":
        man["feature_schema_version"] = SCHEMA + 1
        check = "schema_version"
    elif kind == "length":
        man["feature_length"] = F + 1
        check = "feature_length"
    elif kind == "pickle":
        data = pickle.dumps(m)
    elif kind == "evil_pickle":
        data = pickle.dumps(_Evil(tmp_path / "pwned"))
    elif kind == "untrusted_type":
        data = sio.dumps({"model": m, "hook": threading.Thread})
    elif kind == "estimator":
        x, _ = separable()
        data = sio.dumps(LogisticRegression().fit(x, (x[:, 0] * 3).astype(int)))  # 3 classes
        check = "estimator"
    elif kind == "manifest":
        (tmp_path / "current.json").write_text('{"format": "zenpick-model-manifest/1", "model')
        return "manifest"
    elif kind == "missing_file":
        man["model_file"] = pub.model_file_name(7)
        check = "file"
    (tmp_path / name).write_bytes(data)
    man["sha256"] = hashlib.sha256(data).hexdigest()
    if kind == "checksum":
        man["sha256"] = "0" * 64
    pub.write_atomic(tmp_path / "current.json", json.dumps(man).encode())
    return check


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


KINDS = ["corrupt", "truncated", "checksum", "schema", "length", "pickle", "evil_pickle",
         "untrusted_type", "estimator", "manifest", "missing_file"]


@pytest.mark.parametrize("kind", KINDS)
def test_bad_model_is_refused_naming_the_check_and_the_old_one_stays(tmp_path, kind):
    w = ModelWatcher(tmp_path, SCHEMA, F)
    m, _, _ = fitted()
    put(tmp_path, m)
    assert w.refresh() and w.current().version == 1
    old = w.current()
    # start over in a fresh directory state: v1 good + bad v2 on top
    for p in tmp_path.iterdir():
        p.unlink()
    check = _bad_model(tmp_path, kind)
    with capture_logs() as logs:
        assert w.refresh() is False
    assert w.current() is old
    assert w.last_refusal is not None and w.last_refusal.check == check
    refused = [e for e in logs if e["event"] == "model_refused"]
    assert len(refused) == 1 and refused[0]["check"] == check
    assert refused[0]["serving_version"] == 1
    assert not (tmp_path / "pwned").exists()  # no code from the file ran
    # refused once, not retried on every poll
    with capture_logs() as logs2:
        assert w.refresh() is False
    assert not [e for e in logs2 if e["event"] == "model_refused"]
    # a good model published after the bad one is taken
    put(tmp_path, m)
    assert w.refresh() is True and w.current().version > 1
    w.stop()


def test_no_model_is_a_normal_state(tmp_path):
    w = ModelWatcher(tmp_path / "not-yet", SCHEMA, F)
    assert w.refresh() is False and w.current() is None and w.last_refusal is None
    assert w.load_async().result() is None
    w.stop()


def test_canary_is_fixed_and_sized():
    c = canary_vectors(7)
    assert c.shape == (2, 7) and c.dtype == np.float32
    np.testing.assert_array_equal(c, canary_vectors(7))


def test_validate_checks_the_bytes_it_loads(tmp_path):
    """The sha256 is checked on the very bytes deserialised (one read)."""
    m, x, _ = fitted()
    put(tmp_path, m)
    mod = validate(tmp_path, SCHEMA, F)
    np.testing.assert_allclose(mod.score(x), m.predict_proba(x)[:, 1])


def test_background_watcher_swaps_while_a_reader_picks(tmp_path):
    m, x, _ = fitted()
    slot = ModelSlot()
    w = ModelWatcher(tmp_path, SCHEMA, F, slot=slot)
    w.start(period=0.01)
    seen = []
    try:
        for _ in range(3):
            put(tmp_path, m)
            deadline = time.monotonic() + 10
            target = pub.read_manifest(tmp_path)["model_version"]
            while time.monotonic() < deadline:
                cur = slot.current()  # once per "pick"
                if cur is not None:
                    assert cur.score(x[:3]).shape == (3,)
                    if cur.version == target:
                        seen.append(cur.version)
                        break
                time.sleep(0.005)
    finally:
        w.stop()
    assert seen == [1, 2, 3] and w.last_refusal is None


# --- size caps: refused before anything is inflated or loaded ---------------------------

BOMB_BYTES = 256 * 1024 * 1024  # what the bombs below inflate to (the cap is 32 MiB)


def _plant(d: Path, data: bytes, version: int = 1) -> dict:
    """Put ``data`` as model ``version`` with a manifest (current.json and beside it)
    that matches its sha256, as a planted file would come."""
    d.mkdir(parents=True, exist_ok=True)
    name = pub.model_file_name(version)
    (d / name).write_bytes(data)
    man = {"format": pub.MANIFEST_FORMAT, "model_file": name, "model_version": version,
           **fields(), "sha256": hashlib.sha256(data).hexdigest()}
    (d / "current.json").write_text(json.dumps(man))
    (d / pub.sidecar_name(version)).write_text(json.dumps(man))
    return man


def _deflate_zeros(n: int) -> bytes:
    """Raw deflate stream of ``n`` zero bytes (made in 1 MiB steps: little memory)."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = bytes(1 << 20)
    out = [c.compress(block) for _ in range(n >> 20)]
    return b"".join(out) + c.flush()


def _zip_by_hand(name: str, comp: bytes, method: int, crc: int, declared: int) -> bytes:
    """A one-member zip whose headers say what we want (``declared`` may lie)."""
    fn = name.encode()
    local = struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, method, 0, 0, crc, len(comp),
                        declared, len(fn), 0) + fn
    cd = struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, method, 0, 0, crc,
                     len(comp), declared, len(fn), 0, 0, 0, 0, 0, 0) + fn
    eocd = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, 1, 1, len(cd),
                       len(local) + len(comp), 0)
    return local + comp + cd + eocd


@pytest.fixture(scope="module")
def bomb_stream() -> bytes:
    return _deflate_zeros(BOMB_BYTES)


def _bomb(kind: str, stream: bytes) -> bytes:
    if kind == "honest":     # the directory says 256 MiB
        return _zip_by_hand("schema.json", stream, zipfile.ZIP_DEFLATED,
                            zlib.crc32(bytes(BOMB_BYTES)), BOMB_BYTES)
    if kind == "lying":      # says 1 KiB (with the CRC of 1 KiB of zeros), inflates to 256 MiB
        return _zip_by_hand("schema.json", stream, zipfile.ZIP_DEFLATED,
                            zlib.crc32(bytes(1024)), 1024)
    if kind == "members":    # 5000 empty members: a directory that costs memory to parse
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
            for i in range(5000):
                z.writestr(f"{i}.npy", b"")
        return buf.getvalue()
    if kind == "bzip2":      # bzip2 members inflate without bound while zipfile reads them
        return _zip_by_hand("schema.json", bz2.compress(b"{}"), zipfile.ZIP_BZIP2,
                            zlib.crc32(b"{}"), 2)
    raise AssertionError(kind)


def _peak_growth(fn) -> tuple[Any, int]:
    """(what ``fn()`` returned or raised, peak traced allocation growth in bytes)."""
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        try:
            out = fn()
        except Exception as e:  # the refusal is what we look at
            out = e
        return out, tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("kind, words", [
    ("honest", "declare 268435456 bytes unpacked, cap 33554432"),
    ("lying", "inflates past the 1024 bytes it declares"),
    ("members", "5000 zip directory entries or more, cap 2048"),
    ("bzip2", "zip method 12 (allowed: stored, deflate)"),
])
def test_a_zip_bomb_is_refused_by_the_size_cap_before_it_inflates(tmp_path, bomb_stream,
                                                                  kind, words):
    """A bomb with a matching manifest is refused by ``size``, and loading it grows
    the loader by less than 8 MiB (it inflates to 256 MiB: 323 MB grew before)."""
    data = _bomb(kind, bomb_stream)
    assert len(data) < 2 * 1024 * 1024
    _plant(tmp_path, data)
    err, growth = _peak_growth(lambda: validate(tmp_path, SCHEMA, F))
    assert isinstance(err, ModelRefused) and err.check == "size", err
    assert words in err.detail
    assert growth < 8 * 1024 * 1024, f"loader grew by {growth / 2**20:.1f} MiB"


def test_a_file_over_the_cap_is_refused_before_it_is_read(tmp_path):
    """A 1 GiB (sparse) model file: refused naming its size and the cap, unread."""
    man = _plant(tmp_path, b"")
    with open(tmp_path / man["model_file"], "wb") as fh:
        fh.truncate(1 << 30)
    err, growth = _peak_growth(lambda: validate(tmp_path, SCHEMA, F))
    assert isinstance(err, ModelRefused) and err.check == "size", err
    assert f"{1 << 30} bytes on disk, cap {32 * 1024 * 1024}" in err.detail
    assert growth < 1024 * 1024


def test_the_cap_is_configurable_and_a_real_model_is_far_below_the_default(tmp_path):
    m, _, _ = fitted(n=2000)
    man = put(tmp_path, m)
    z = zipfile.ZipFile(tmp_path / man["model_file"])
    unpacked = sum(i.file_size for i in z.infolist())
    assert unpacked * 4 < ModelLimits().max_bytes and len(z.infolist()) * 4 < 2048
    assert validate(tmp_path, SCHEMA, F, limits=ModelLimits(max_bytes=unpacked)).version == 1
    with pytest.raises(ModelRefused, match="size") as e:
        validate(tmp_path, SCHEMA, F, limits=ModelLimits(max_bytes=unpacked - 1))
    assert f"declare {unpacked} bytes unpacked, cap {unpacked - 1}" in e.value.detail
    w = ModelWatcher(tmp_path, SCHEMA, F, limits=ModelLimits(max_bytes=1000))
    assert w.refresh() is False and w.last_refusal.check == "size"
    assert f"cap {1000}" in w.last_refusal.detail
    w.stop()
    with pytest.raises(ValueError, match="cap 1000"):   # the trainer publishes no larger
        pub.publish(tmp_path, m, fields(), max_bytes=1000)
    assert pub.model_versions(tmp_path) == [1]


@pytest.mark.timeout(30)
def test_a_fifo_or_a_symlink_in_place_of_a_model_file_is_refused_at_once(tmp_path):
    """Neither blocks the loader (a FIFO's open waits for a writer) nor is followed."""
    man = _plant(tmp_path, b"")
    path = tmp_path / man["model_file"]
    path.unlink()
    os.mkfifo(path)
    with pytest.raises(ModelRefused, match="not a regular file") as e:
        validate(tmp_path, SCHEMA, F)
    assert e.value.check == "file"
    path.unlink()
    m, _, _ = fitted()
    elsewhere = tmp_path / "elsewhere"
    real = put(elsewhere, m)
    path.symlink_to(elsewhere / real["model_file"])
    _plant(tmp_path, (elsewhere / real["model_file"]).read_bytes())
    path.unlink()
    path.symlink_to(elsewhere / real["model_file"])
    with pytest.raises(ModelRefused) as e:
        validate(tmp_path, SCHEMA, F)
    assert e.value.check == "file"
    (tmp_path / "current.json").unlink()
    os.mkfifo(tmp_path / "current.json")     # a FIFO manifest does not block the watcher
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.refresh(timeout=10) is False and w.last_refusal.check == "manifest"
    w.stop()


# --- the estimator allow-list -------------------------------------------------------------

def _foreign(kind: str):
    x, y = separable()
    if kind == "logistic":
        return LogisticRegression().fit(x, y)
    if kind == "random_forest":
        return RandomForestClassifier(n_estimators=5, random_state=0).fit(x, y)
    if kind == "pipeline":
        return make_pipeline(StandardScaler(), make_forest(200, n_estimators=5)).fit(x, y)
    if kind == "foreign_tree":      # our forest with one tree swapped for another type
        m = make_forest(200, n_estimators=5).fit(x, y)
        m.estimators_[2] = DecisionTreeClassifier(random_state=0).fit(x, y)
        return m
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["logistic", "random_forest", "pipeline", "foreign_tree"])
def test_a_foreign_classifier_of_the_right_width_is_refused(tmp_path, kind):
    """skops loads these (they are scikit-learn types) and they score the right
    width with classes [0, 1]; only the trainer's forest type passes."""
    model = _foreign(kind)
    x, _ = separable()
    assert model.predict_proba(x[:2]).shape == (2, 2)
    data = sio.dumps(model)
    assert sio.loads(data, trusted=sio.get_untrusted_types(data=data)) is not None
    _plant(tmp_path, data)
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.refresh() is False and w.current() is None
    assert w.last_refusal.check == "estimator", w.last_refusal
    allowed = ALLOWED_TREE if kind == "foreign_tree" else ALLOWED_ESTIMATOR
    assert f"allowed: {allowed}" in w.last_refusal.detail or (
        kind == "foreign_tree" and f"tree 2 is not a fitted {allowed}" in w.last_refusal.detail)
    w.stop()


def test_the_allow_list_names_what_the_trainer_makes():
    m, _, _ = fitted()
    assert f"{type(m).__module__}.{type(m).__qualname__}" == ALLOWED_ESTIMATOR
    t = m.estimators_[0]
    assert f"{type(t).__module__}.{type(t).__qualname__}" == ALLOWED_TREE
    assert estimator_problem(m, F) is None
    assert "on 13 features, got classes=[0 1] n_features_in_=12" in estimator_problem(m, F + 1)


# --- restart: fall back to the newest valid published file --------------------------------

def _five(d: Path) -> list[dict]:
    m, _, _ = fitted()
    return [put(d, m) for _ in range(5)]


def _spoil_current(d: Path, how: str) -> None:
    cur = d / "current.json"
    if how == "missing":
        cur.unlink()
    elif how == "not_json":
        cur.write_bytes(b"\x00garbage{")
    elif how == "bad_model":     # names a v6 whose file fails its checksum
        man = json.loads(cur.read_text())
        (d / pub.model_file_name(6)).write_bytes(b"PK\x03\x04 not the model")
        cur.write_text(json.dumps({**man, "model_file": pub.model_file_name(6),
                                   "model_version": 6}))
    elif how == "wrong_schema":  # names v5 but says another feature schema
        man = json.loads(cur.read_text())
        cur.write_text(json.dumps({**man, "feature_schema_version": SCHEMA + 7,
                                   "sha256": "1" * 64}))


@pytest.mark.parametrize("how", ["missing", "not_json", "bad_model", "wrong_schema"])
def test_a_bad_current_json_falls_back_to_the_newest_valid_file_at_once(tmp_path, how):
    _five(tmp_path)
    _spoil_current(tmp_path, how)
    w = ModelWatcher(tmp_path, SCHEMA, F)
    with capture_logs() as logs:
        assert w.refresh() is True           # one refresh: no seconds of random picks
    assert w.current().version == 5
    events = [e["event"] for e in logs]
    assert "model_fallback" in events and events[-1] == "model_swapped"
    if how != "missing":
        assert w.last_refusal is not None and events[0] == "model_refused"
    assert w.refresh() is False and w.current().version == 5   # settled: nothing retried
    w.stop()


def test_fallback_skips_bad_files_newest_first_and_says_why(tmp_path):
    mans = _five(tmp_path)
    _spoil_current(tmp_path, "not_json")
    f5 = tmp_path / mans[4]["model_file"]
    f5.write_bytes(f5.read_bytes()[:-10])                           # v5 damaged on disk
    (tmp_path / pub.sidecar_name(4)).write_text("{")                # v4's manifest unreadable
    x, y = separable()
    lr = sio.dumps(LogisticRegression().fit(x, y))                  # v3: a foreign classifier
    (tmp_path / mans[2]["model_file"]).write_bytes(lr)
    (tmp_path / pub.sidecar_name(3)).write_text(json.dumps(
        {**mans[2], "sha256": hashlib.sha256(lr).hexdigest()}))
    w = ModelWatcher(tmp_path, SCHEMA, F)
    with capture_logs() as logs:
        assert w.refresh() is True
    assert w.current().version == 2
    skipped = {e["file"]: e["check"] for e in logs if e["event"] == "model_skipped"}
    assert skipped == {"model-000005.skops": "checksum", "model-000004.json": "manifest",
                       "model-000003.skops": "estimator"}
    fb = next(e for e in logs if e["event"] == "model_fallback")
    assert fb["model_version"] == 2 and [s["file"] for s in fb["skipped"]] == [
        "model-000005.skops", "model-000003.skops"]
    assert set(w.skipped) == set(skipped)
    w.stop()


def test_fallback_never_goes_back_past_the_model_serving(tmp_path):
    """While v5 serves, a current.json spoiled later keeps v5 (nothing older is
    taken); a new valid publish is taken as usual."""
    _five(tmp_path)
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.refresh() and w.current().version == 5
    _spoil_current(tmp_path, "bad_model")
    assert w.refresh() is False and w.current().version == 5
    assert w.last_refusal.check == "checksum"
    m, _, _ = fitted()
    put(tmp_path, m)
    assert w.refresh() is True and w.current().version == 7
    w.stop()


def test_the_daemon_serves_the_fallback_when_its_learning_starts(tmp_path):
    """``Training.start`` (awaited by the daemon before READY) returns with the
    newest valid model serving although current.json is bad."""
    from zenpickd.training import Training

    _five(tmp_path / "models")
    _spoil_current(tmp_path / "models", "bad_model")
    from zenpickd.config import parse

    cfg = parse({"cell": {"state_dir": str(tmp_path)}, "learning": {"schedule": "never"}})
    assert cfg.models_dir == tmp_path / "models"
    tr = Training(cfg, clock=None, schema_version=SCHEMA, feature_length=F)

    async def go():
        await tr.start(0, spawn=None)
        return tr.current()

    cur = asyncio.run(go())
    assert cur is not None and cur.version == 5
    assert tr.status()["model_refused"] is not None
    tr.models.stop()


# --- planted files and pruning ------------------------------------------------------------

def test_planted_files_never_take_the_keep_slots_and_are_never_loaded(tmp_path):
    m, _, _ = fitted()
    own = [put(tmp_path, m) for _ in range(3)]
    good = (tmp_path / own[0]["model_file"]).read_bytes()
    x, y = separable()
    lr = sio.dumps(LogisticRegression().fit(x, y))
    (tmp_path / pub.model_file_name(99)).write_bytes(good)        # a copy, no manifest
    (tmp_path / pub.model_file_name(98)).write_bytes(b"junk")     # junk with a manifest
    (tmp_path / pub.sidecar_name(98)).write_text(json.dumps(
        {**own[0], "model_file": pub.model_file_name(98), "model_version": 98}))
    (tmp_path / pub.sidecar_name(97)).write_text(json.dumps(own[0]))  # a manifest alone
    (tmp_path / pub.model_file_name(50)).write_bytes(lr)          # a foreign classifier
    (tmp_path / "notes.txt").write_text("operator's notes")       # not named like a model
    (tmp_path / "model-7.skops").write_bytes(good)
    with capture_logs() as logs:
        man, _ = pub.publish(tmp_path, m, fields(), keep=2)
    assert man["model_version"] == 100                              # versions still only grow
    assert pub.model_versions(tmp_path) == [3, 100]                 # the keep slots: own files
    assert pub.sidecar_versions(tmp_path) == [3, 100]
    aside = sorted(p.name for p in (tmp_path / "set-aside").iterdir())
    assert aside == ["model-000050.skops", "model-000097.json", "model-000098.json",
                     "model-000098.skops", "model-000099.skops"]
    assert (tmp_path / "set-aside" / "model-000099.skops").read_bytes() == good  # not deleted
    assert {e["file"] for e in logs if e["event"] == "model_file_set_aside"} == set(aside)
    assert (tmp_path / "notes.txt").exists() and (tmp_path / "model-7.skops").exists()
    # never loaded: with current.json and the own files gone, only planted files remain
    (tmp_path / "current.json").unlink()
    for v in (3, 100):
        (tmp_path / pub.model_file_name(v)).unlink()
    (tmp_path / pub.model_file_name(200)).write_bytes(good)
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.refresh() is False and w.current() is None
    w.stop()


def test_a_directory_from_before_manifests_beside_models_keeps_its_current_model(tmp_path):
    m, _, _ = fitted()
    for _ in range(3):
        put(tmp_path, m)
    for v in (1, 2, 3):                       # as the earlier layout wrote it
        (tmp_path / pub.sidecar_name(v)).unlink()
    pub.publish(tmp_path, m, fields(), keep=5)
    assert pub.model_versions(tmp_path) == [3, 4] and pub.sidecar_versions(tmp_path) == [3, 4]
    assert sorted(p.name for p in (tmp_path / "set-aside").iterdir()) == [
        "model-000001.skops", "model-000002.skops"]
    (tmp_path / "current.json").unlink()
    w = ModelWatcher(tmp_path, SCHEMA, F)
    assert w.refresh() and w.current().version == 4
    w.stop()
