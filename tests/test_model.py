"""Model files and hot-swap: atomic publish, trusted types, every refusal check."""

from __future__ import annotations

import hashlib
import json
import pickle
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import skops.io as sio
from sklearn.linear_model import LogisticRegression
from structlog.testing import capture_logs

from zenpickd.learning import publish as pub
from zenpickd.learning.forest import make_forest
from zenpickd.learning.model import ModelSlot, ModelWatcher, canary_vectors, validate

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
    m, _, _ = fitted()
    for _ in range(4):
        put(tmp_path, m)
    (tmp_path / pub.model_file_name(9)).write_bytes(b"orphan from a killed trainer")
    man, _ = pub.publish(tmp_path, m, fields(), keep=2)
    assert man["model_version"] == 10
    assert pub.model_versions(tmp_path) == [9, 10]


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
