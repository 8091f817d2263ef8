"""Trainer: rounds, schedules, protocol, and SIGKILL while it publishes."""

from __future__ import annotations

import json
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from zenpickd.learning import publish as pub
from zenpickd.learning.model import ModelWatcher, validate
from zenpickd.learning.publish import ManifestError
from zenpickd.learning.store import Attempt, AttemptStore
from zenpickd.learning.trainer import Trainer, TrainerConfig

REPO = Path(__file__).resolve().parents[1]
F = 10
SCHEMA = 4


def add(store: AttemptStore, n: int, seed: int, schema: int = SCHEMA) -> None:
    """n separable attempts: success iff x0 + x1 > 1."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        f = rng.uniform(0, 1, F).astype(np.float32)
        store.record(Attempt(x=0, y=0, z=0, angle=0, opening=0.04, extra_opening=0,
                             features=f, schema_version=schema, label=int(f[0] + f[1] > 1)))


def make(tmp_path: Path, **kw) -> tuple[AttemptStore, Trainer]:
    s = AttemptStore(tmp_path / "a.db")
    t = Trainer(TrainerConfig(db=tmp_path / "a.db", models=tmp_path / "models",
                              schema_version=SCHEMA, **kw))
    return s, t


def test_round_on_separable_data_scores_positives_above_negatives(tmp_path):
    s, t = make(tmp_path, min_samples=20, min_per_class=3)
    add(s, 300, seed=1)
    add(s, 5, seed=2, schema=SCHEMA + 1)  # another feature schema: not trained on
    ev = t.round()
    assert ev["event"] == "model_published" and ev["version"] == 1
    man = ev["manifest"]
    assert man["sample_count"] == 300 and man["feature_length"] == F
    assert man["feature_schema_version"] == SCHEMA and man["max_attempt_id"] == 305
    assert 0.8 < man["oob_score"] <= 1.0
    assert man == pub.read_manifest(tmp_path / "models")
    model = validate(tmp_path / "models", SCHEMA, F)
    rng = np.random.default_rng(9)
    x = rng.uniform(0, 1, (400, F)).astype(np.float32)
    y = x[:, 0] + x[:, 1] > 1
    sc = model.score(x)
    from sklearn.metrics import roc_auc_score

    assert roc_auc_score(y, sc) > 0.95
    assert sc[y].mean() > sc[~y].mean() + 0.2
    assert t.round()["event"] == "round_skipped"  # nothing new
    t.close()
    s.close()


def test_waits_for_enough_data_with_both_outcomes(tmp_path):
    s, t = make(tmp_path, min_samples=20, min_per_class=6)
    assert t.round()["event"] == "round_skipped"  # empty store
    add(s, 10, seed=1)  # 5 successes, 5 failures
    ev = t.round()
    assert ev["event"] == "waiting_for_data" and ev["sample_count"] == 10
    for _ in range(30):  # plenty of data, one outcome only
        s.record(Attempt(x=0, y=0, z=0, angle=0, opening=0.04, extra_opening=0,
                         features=np.zeros(F, np.float32), schema_version=SCHEMA, label=1))
    ev = t.round()
    assert ev["event"] == "waiting_for_data" and ev["sample_count"] == 40
    add(s, 40, seed=3)
    assert t.round()["event"] == "model_published"
    t.close()
    s.close()


def test_restarted_trainer_does_not_retrain_on_the_same_data(tmp_path):
    s, t = make(tmp_path)
    add(s, 60, seed=1)
    assert t.round()["event"] == "model_published"
    t.close()
    t2 = Trainer(t.cfg)
    assert t2.last_id == 60 and t2.round()["event"] == "round_skipped"
    add(s, 1, seed=5)
    assert t2.round()["version"] == 2
    t2.close()
    s.close()


class Proc:
    """A trainer subprocess whose stdout JSON lines arrive on a queue."""

    def __init__(self, tmp_path: Path, *args: str, env: dict | None = None) -> None:
        cmd = [sys.executable, "-m", "zenpickd.learning.trainer", "--db", str(tmp_path / "a.db"),
               "--models", str(tmp_path / "models"), "--schema-version", str(SCHEMA),
               "--min-samples", "20", "--min-per-class", "3", "--poll", "0.05", "--nice", "0",
               *args]
        e = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, env=e, cwd=REPO)
        self.q: queue.Queue = queue.Queue()
        self.err: list[bytes] = []
        threading.Thread(target=self._pump, daemon=True).start()
        threading.Thread(target=lambda: self.err.extend(self.p.stderr), daemon=True).start()
        assert self.next(30)["event"] == "started"

    def _pump(self) -> None:
        for line in self.p.stdout:
            self.q.put(json.loads(line))  # every stdout line must be JSON
        self.q.put(None)

    def next(self, timeout: float = 20.0) -> dict | None:
        return self.q.get(timeout=timeout)

    def quiet_for(self, seconds: float) -> bool:
        try:
            ev = self.q.get(timeout=seconds)
        except queue.Empty:
            return True
        raise AssertionError(f"unexpected event {ev}")

    def send(self, line: str) -> None:
        self.p.stdin.write(line.encode() + b"\n")
        self.p.stdin.flush()

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait()


def test_stdin_schedule_trains_on_request_and_exits_on_eof(tmp_path):
    s = AttemptStore(tmp_path / "a.db")
    pr = Proc(tmp_path, "--schedule", "stdin")
    try:
        pr.send("train")
        assert pr.next()["event"] == "round_skipped"  # empty store
        add(s, 5, seed=1)
        pr.send("train")
        assert pr.next()["event"] == "waiting_for_data"
        add(s, 75, seed=2)
        assert pr.quiet_for(0.3)  # no round without a request
        pr.send("train")
        ev = pr.next()
        assert ev["event"] == "model_published" and ev["version"] == 1
        assert Path(ev["path"]).name == ev["manifest"]["model_file"]
        pr.send("train")
        assert pr.next()["event"] == "round_skipped"
        pr.send("bogus")
        assert pr.next()["event"] == "round_failed"
        pr.p.stdin.close()
        assert pr.next() == {"event": "stopping", "reason": "stdin closed"}
        assert pr.p.wait(10) == 0
        logs = [json.loads(x) for x in pr.err]
        assert any(e["event"] == "model_published" and e["samples"] == 80 for e in logs)
    finally:
        pr.kill()
        s.close()


def test_every_n_schedule_trains_exactly_at_n_new_attempts(tmp_path):
    s = AttemptStore(tmp_path / "a.db")
    pr = Proc(tmp_path, "--schedule", "every-n", "--n", "30")
    try:
        add(s, 29, seed=1)
        assert pr.quiet_for(0.5)
        add(s, 1, seed=2)
        ev = pr.next()
        assert ev["event"] == "model_published" and ev["manifest"]["sample_count"] == 30
        add(s, 29, seed=3)
        assert pr.quiet_for(0.5)
        add(s, 1, seed=4)
        ev = pr.next()
        assert ev["version"] == 2 and ev["manifest"]["sample_count"] == 60
        pr.p.send_signal(signal.SIGTERM)
        assert pr.next()["event"] == "stopping" and pr.p.wait(10) == 0
    finally:
        pr.kill()
        s.close()


def test_interval_schedule_skips_rounds_with_nothing_new(tmp_path):
    s = AttemptStore(tmp_path / "a.db")
    add(s, 50, seed=1)
    pr = Proc(tmp_path, "--schedule", "interval", "--interval", "0.2")
    try:
        assert pr.next()["event"] == "model_published"
        assert [pr.next()["event"] for _ in range(3)] == ["round_skipped"] * 3
        add(s, 5, seed=2)
        ev = pr.next()
        while ev["event"] == "round_skipped":  # the insert may land mid-interval
            ev = pr.next()
        assert ev["event"] == "model_published" and ev["manifest"]["sample_count"] == 55
        pr.p.send_signal(signal.SIGTERM)
        while (ev := pr.next())["event"] != "stopping":
            pass
        assert pr.p.wait(10) == 0
    finally:
        pr.kill()
        s.close()


@pytest.mark.timeout(120)
def test_sigkill_while_publishing_never_exposes_a_partial_model(tmp_path):
    s = AttemptStore(tmp_path / "a.db")
    models = tmp_path / "models"
    models.mkdir()
    watcher = ModelWatcher(models, SCHEMA, F)
    watcher.start(period=0.002)  # the daemon side polls hard during the writes
    rnd = random.Random(7)
    pause = 0.25  # ZENPICK_PUBLISH_PAUSE_S: in mid-file of the model and of the manifest
    killed_mid_write = 0
    try:
        for k in range(6):
            add(s, 40, seed=k)
            pr = Proc(tmp_path, "--schedule", "stdin", env={"ZENPICK_PUBLISH_PAUSE_S": str(pause)})
            pr.send("train")
            deadline = time.monotonic() + 30
            while not any(p.name.startswith(".tmp-") for p in models.iterdir()):
                assert time.monotonic() < deadline, "trainer never started writing"
                time.sleep(0.002)
            time.sleep(rnd.uniform(0.0, 2.2 * pause))  # model write, rename, manifest write
            killed_mid_write += any(p.name.startswith(".tmp-") for p in models.iterdir())
            pr.kill()
            # what a daemon starting now would load: the last complete model or none
            try:
                m = validate(models, SCHEMA, F)
                assert m.version <= k + 1
            except Exception as e:
                assert "no manifest" in str(e), e
        assert killed_mid_write >= 2
        # a clean run afterwards publishes and tidies the partial files away
        add(s, 10, seed=99)
        pr = Proc(tmp_path, "--schedule", "stdin")
        pr.send("train")
        ev = pr.next()
        assert ev["event"] == "model_published"
        pr.p.stdin.close()
        pr.p.wait(10)
        assert not [p for p in models.iterdir() if p.name.startswith(".tmp-")]
        deadline = time.monotonic() + 10
        while (watcher.current() is None or watcher.current().version != ev["version"]):
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        watcher.stop()
        s.close()
    assert watcher.last_refusal is None  # it never saw a half-written file
    with pytest.raises(ManifestError):
        pub.read_manifest(tmp_path)  # (sanity: the helper raises where there is none)


def _real_attempts(store: AttemptStore, n: int, seed: int, schema: int, with_flags: bool):
    """n attempts with real raw slices (and, if asked, unknown flags), recorded under
    ``schema`` with that schema's features; success iff the centre slice rises."""
    from zenpickd.perception.features import featurize, schema_config
    from zenpickd.perception.handles_types import Handles

    cfg = schema_config(schema)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        label = int(rng.random() < 0.5)
        sl = rng.normal(0, 0.002, (1, 3, 80, 39)).astype(np.float32)
        if label:
            sl[0, 1, 30:50, 10:30] += 0.05
        unk = (rng.random((1, 3, 80, 39)) < 0.1).astype(np.uint8)
        z = np.zeros(1)
        h = Handles(x=z, y=z, z=[0.03], angle=z, opening=[0.08], extra=[0.02], weight=z)
        f = featurize(sl, h, cfg, unknown_slices=unk if cfg.use_unknown else None)[0]
        store.record(Attempt(x=0, y=0, z=0.03, angle=0, opening=0.08, extra_opening=0.02,
                             features=f, schema_version=schema, label=label, slices=sl[0],
                             unknown_slices=unk[0] if with_flags else None))


@pytest.mark.parametrize("with_flags", [True, False], ids=["flags-stored", "no-flags"])
def test_switching_the_feature_schema_refeaturises_old_attempts(tmp_path, with_flags):
    """A cell that switches picking.use_unknown (schema 1 -> 2) keeps training: the
    first round on schema 2 re-featurises the schema-1 attempts from their slices."""
    from zenpickd.perception.features import feature_length, schema_config

    s = AttemptStore(tmp_path / "a.db")
    _real_attempts(s, 60, seed=1, schema=1, with_flags=with_flags)
    t = Trainer(TrainerConfig(db=tmp_path / "a.db", models=tmp_path / "m", schema_version=2))
    ev = t.round()
    assert ev["event"] == "model_published", ev
    man = ev["manifest"]
    assert man["feature_schema_version"] == 2
    assert man["feature_length"] == feature_length(schema_config(2)) == 1953
    assert man["sample_count"] == 60 and man["refeaturised"] == 60
    model = validate(tmp_path / "m", 2, 1953)          # what the daemon would load
    # new attempts of schema 2 join the re-featurised ones; only new ones are computed
    _real_attempts(s, 10, seed=2, schema=2, with_flags=True)
    ev = t.round()
    assert ev["event"] == "model_published" and ev["manifest"]["sample_count"] == 70
    assert ev["manifest"]["refeaturised"] == 60
    # and it learned something from the re-featurised rows
    s2 = AttemptStore(tmp_path / "b.db")
    _real_attempts(s2, 40, seed=3, schema=2, with_flags=True)
    x, y, _ = s2.load_training(2)
    p = model.score(x)
    assert p[y == 1].mean() > p[y == 0].mean() + 0.2
    s.close()
    s2.close()
    t.close()


def _gone_trainer(tmp_path: Path, schedule: list[str], poll: str) -> subprocess.Popen:
    """A trainer whose first stdout line (``started``) has been read."""
    cmd = [sys.executable, "-m", "zenpickd.learning.trainer", "--db", str(tmp_path / "a.db"),
           "--models", str(tmp_path / "models"), "--schema-version", str(SCHEMA),
           "--min-samples", "20", "--min-per-class", "3", "--poll", poll, "--nice", "0",
           *schedule]
    p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)},
                         cwd=REPO)
    assert json.loads(p.stdout.readline())["event"] == "started"
    return p


@pytest.mark.parametrize("how", ["write", "idle", "eof", "every-n", "interval"])
def test_trainer_exits_quietly_when_the_daemon_it_served_is_gone(tmp_path, how):
    """Its stdout closed (the daemon gone): one JSON log line, exit 0, no traceback.

    ``write``: a round's reply hits the closed pipe (BrokenPipeError);
    ``idle``: no round pending, the closed pipe is noticed between polls;
    ``eof``: stdin and stdout both closed, as when the daemon dies;
    ``every-n`` / ``interval``: the other schedules notice it between rounds."""
    s = AttemptStore(tmp_path / "a.db")
    add(s, 40, seed=1)
    schedule = {"write": ["--schedule", "stdin"], "idle": ["--schedule", "stdin"],
                "eof": ["--schedule", "stdin"], "every-n": ["--schedule", "every-n", "--n", "500"],
                "interval": ["--schedule", "interval", "--interval", "3600"]}[how]
    # a long poll in "write" so that the write, not the idle check, meets the closed pipe
    p = _gone_trainer(tmp_path, schedule, poll="30" if how == "write" else "0.05")
    try:
        p.stdout.close()
        if how == "write":
            p.stdin.write(b"train\n")
            p.stdin.flush()
        elif how == "eof":
            p.stdin.close()
        rc = p.wait(60)
        err = p.stderr.read().decode()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        s.close()
    assert rc == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception" not in err
    lines = [json.loads(x) for x in err.splitlines()]          # every line is JSON
    stopping = [e for e in lines if e["event"] == "trainer_stopping"]
    assert len(stopping) == 1 and stopping[0]["reason"] == "daemon gone: stdout closed", lines
    if how == "write":        # the round ran (and published) before its reply met the pipe
        assert any(e["event"] == "model_published" for e in lines)
        assert pub.read_manifest(tmp_path / "models")["model_version"] == 1
