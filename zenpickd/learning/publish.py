"""Model files and their manifest, written so that a reader never sees half of one.

Layout of the model directory::

    model-000007.skops   a fitted classifier, skops format (no pickle)
    model-000008.skops
    current.json         the manifest of the model in use: the commit point

Every file is written to a temporary name in the same directory, fsynced,
renamed onto its final name with ``os.replace`` (atomic on POSIX) and the
directory fsynced. The model file is published first, the manifest after
it: a reader that trusts only ``current.json`` and checks the model's
sha256 against it never uses a partial or unannounced file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import zipfile
from pathlib import Path
from typing import Any

import sklearn
import skops
import skops.io as sio

#: Name of the manifest of the current model.
MANIFEST_NAME = "current.json"
#: Manifest format tag; a reader refuses other formats.
MANIFEST_FORMAT = "zenpick-model-manifest/1"
#: Types a model file may contain beyond skops' defaults (scikit-learn
#: estimators, numpy arrays and dtypes). Written out, checked by a test
#: against ``skops.io.get_untrusted_types`` of a forest made in code.
TRUSTED_TYPES: tuple[str, ...] = ("sklearn.tree._tree.Tree",)

_MODEL_RE = re.compile(r"^model-(\d{6,})\.skops$")
_TMP_PREFIX = ".tmp-"
#: Test hook: seconds to pause in the middle of writing each file (0 = none).
_PAUSE_ENV = "ZENPICK_PUBLISH_PAUSE_S"


class ManifestError(Exception):
    """The manifest is absent, unreadable or incomplete; the message says which."""


def model_file_name(version: int) -> str:
    """File name of model ``version`` (zero-padded so names sort by version)."""
    return f"model-{int(version):06d}.skops"


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` holds either the old or all new bytes."""
    path = Path(path)
    tmp = path.with_name(f"{_TMP_PREFIX}{os.getpid()}-{path.name}")
    pause = float(os.environ.get(_PAUSE_ENV, "0") or 0)
    try:
        with open(tmp, "wb") as fh:
            half = len(data) // 2
            fh.write(data[:half])
            if pause > 0:
                fh.flush()
                time.sleep(pause)
            fh.write(data[half:])
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def model_versions(models_dir: Path) -> list[int]:
    """Versions of the model files present, ascending."""
    out = []
    for p in Path(models_dir).iterdir():
        m = _MODEL_RE.match(p.name)
        if m:
            out.append(int(m.group(1)))
    return sorted(out)


def read_manifest(models_dir: Path) -> dict[str, Any]:
    """The current manifest; ManifestError naming what is wrong."""
    p = Path(models_dir) / MANIFEST_NAME
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ManifestError(f"{p}: no manifest") from None
    try:
        man = json.loads(text)
    except json.JSONDecodeError as e:
        raise ManifestError(f"{p}: not JSON ({e})") from None
    if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT:
        got = man.get("format") if isinstance(man, dict) else type(man).__name__
        raise ManifestError(f"{p}: expected format {MANIFEST_FORMAT!r}, got {got!r}")
    need = {
        "model_file": str, "model_version": int, "feature_schema_version": int,
        "feature_length": int, "sha256": str, "sample_count": int, "positives": int,
    }
    for k, t in need.items():
        if not isinstance(man.get(k), t):
            raise ManifestError(f"{p}: field {k!r} expected {t.__name__}, got {man.get(k)!r}")
    if not _MODEL_RE.match(man["model_file"]):
        raise ManifestError(f"{p}: model_file {man['model_file']!r} is not a model file name")
    return man


def next_version(models_dir: Path) -> int:
    """One above every version seen (in the manifest or as a file): versions only grow."""
    seen = model_versions(models_dir)
    try:
        seen.append(read_manifest(models_dir)["model_version"])
    except ManifestError:
        pass
    return max(seen, default=0) + 1


def clean_temporaries(models_dir: Path) -> list[str]:
    """Remove temporaries left by a killed writer; returns their names."""
    gone = []
    for p in Path(models_dir).iterdir():
        if p.name.startswith(_TMP_PREFIX):
            p.unlink(missing_ok=True)
            gone.append(p.name)
    return gone


def prune(models_dir: Path, keep: int, current_file: str) -> list[str]:
    """Delete all but the newest ``keep`` model files (never the current one)."""
    keep = max(1, int(keep))
    versions = model_versions(models_dir)
    doomed = versions[:-keep]
    out = []
    for v in doomed:
        name = model_file_name(v)
        if name != current_file:
            (Path(models_dir) / name).unlink(missing_ok=True)
            out.append(name)
    return out


def publish(
    models_dir: Path, model: Any, fields: dict[str, Any], keep: int = 5
) -> tuple[dict[str, Any], Path]:
    """Write ``model`` as the next version, then its manifest; prune old files.

    ``fields`` must give feature_schema_version, feature_length, sample_count,
    positives (ints) and may add more (oob_score, training_s, ...). Returns the
    manifest and the model file's path.
    """
    d = Path(models_dir)
    d.mkdir(parents=True, exist_ok=True)
    version = next_version(d)
    data = sio.dumps(model, compression=zipfile.ZIP_DEFLATED, compresslevel=1)
    name = model_file_name(version)
    write_atomic(d / name, data)
    manifest = {
        "format": MANIFEST_FORMAT,
        "model_file": name,
        "model_version": version,
        **fields,
        "sha256": hashlib.sha256(data).hexdigest(),
        "file_bytes": len(data),
        "created_at": time.time(),
        "created_at_iso": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "model_type": f"{type(model).__module__}.{type(model).__qualname__}",
        "sklearn_version": sklearn.__version__,
        "skops_version": skops.__version__,
    }
    write_atomic(d / MANIFEST_NAME, (json.dumps(manifest, indent=1) + "\n").encode())
    prune(d, keep, name)
    return manifest, d / name
