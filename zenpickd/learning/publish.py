"""Model files and their manifests, written so that a reader never sees half of one.

Layout of the model directory::

    model-000007.skops   a fitted classifier, skops format (no pickle)
    model-000007.json    its manifest (the same fields as current.json)
    model-000008.skops
    model-000008.json
    current.json         the manifest of the model in use: the commit point
    set-aside/           files that looked like models but were not the trainer's

Every file is written to a temporary name in the same directory, fsynced,
renamed onto its final name with ``os.replace`` (atomic on POSIX) and the
directory fsynced. The model file is published first, then its own
manifest beside it, then ``current.json``: a reader that trusts only a
manifest and checks the model's sha256 against it never uses a partial or
unannounced file.

A model file is *the trainer's own* when its own manifest is beside it,
names it, carries its version and the sha256 of its bytes (``is_own``).
Only those take the ``keep`` slots when old files are pruned and only
those are candidates when the daemon falls back from a bad
``current.json``; anything else named like a model file is moved into
``set-aside/`` by the next prune (never deleted, never loaded). Files with
other names are left alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import time
import zipfile
from pathlib import Path
from typing import Any

import sklearn
import skops
import skops.io as sio

from zenpickd.logs import get_logger

log = get_logger("zenpickd.learning.publish")

#: Name of the manifest of the current model.
MANIFEST_NAME = "current.json"
#: Manifest format tag; a reader refuses other formats.
MANIFEST_FORMAT = "zenpick-model-manifest/1"
#: Types a model file may contain beyond skops' defaults (scikit-learn
#: estimators, numpy arrays and dtypes). Written out, checked by a test
#: against ``skops.io.get_untrusted_types`` of a forest made in code.
TRUSTED_TYPES: tuple[str, ...] = ("sklearn.tree._tree.Tree",)

#: Default cap on a model file's bytes, on disk and unpacked (the daemon's
#: ``ModelLimits.max_bytes``). Files of the trainer's forest at 50,000 attempts
#: and above: 2.2 MB on disk, 7.1 MB unpacked; the forest settings bound them
#: near 10 MB unpacked whatever the data (docs/learning.md, "Model files").
MAX_MODEL_BYTES = 32 * 1024 * 1024
#: Largest manifest read (ours are about 1.3 kB): a planted huge file is refused unread.
MAX_MANIFEST_BYTES = 64 * 1024
#: Folder (inside the model directory) that prune moves foreign model-like files into.
SET_ASIDE_DIR = "set-aside"

_MODEL_RE = re.compile(r"^model-(\d{6,})\.skops$")
_SIDECAR_RE = re.compile(r"^model-(\d{6,})\.json$")
_TMP_PREFIX = ".tmp-"
#: Test hook: seconds to pause in the middle of writing each file (0 = none).
_PAUSE_ENV = "ZENPICK_PUBLISH_PAUSE_S"


class ManifestError(Exception):
    """The manifest is absent, unreadable or incomplete; the message says which."""


def model_file_name(version: int) -> str:
    """File name of model ``version`` (zero-padded so names sort by version)."""
    return f"model-{int(version):06d}.skops"


def sidecar_name(version: int) -> str:
    """File name of the manifest kept beside model ``version``."""
    return f"model-{int(version):06d}.json"


def read_capped(path: Path, cap: int) -> bytes:
    """All bytes of the regular file ``path``, refusing it before reading when it
    is larger than ``cap`` bytes.

    Raises FileTooLarge (size and cap in the message) or OSError (absent,
    unreadable, a symlink, or not a regular file: a FIFO or a device would
    block or never end). The read stops at ``cap + 1`` bytes, so a file
    that grows while it is read is refused too.
    """
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(f"{path}: not a regular file (mode {stat.filemode(st.st_mode)})")
        if st.st_size > cap:
            raise FileTooLarge(path, st.st_size, cap)
        chunks, got = [], 0
        while got <= cap:
            b = os.read(fd, min(1 << 20, cap + 1 - got))
            if not b:
                break
            chunks.append(b)
            got += len(b)
        if got > cap:
            raise FileTooLarge(path, got, cap)
        return b"".join(chunks)
    finally:
        os.close(fd)


class FileTooLarge(OSError):
    """A file is larger than the cap it is read under."""

    def __init__(self, path: Path, size: int, cap: int) -> None:
        super().__init__(f"{path}: {size} bytes, cap {cap}")
        self.size = size
        self.cap = cap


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


def _versions(models_dir: Path, pattern: re.Pattern) -> list[int]:
    try:
        names = [p.name for p in Path(models_dir).iterdir()]
    except FileNotFoundError:
        return []
    return sorted(int(m.group(1)) for n in names if (m := pattern.match(n)))


def model_versions(models_dir: Path) -> list[int]:
    """Versions of the files named like model files (own or not), ascending."""
    return _versions(models_dir, _MODEL_RE)


def sidecar_versions(models_dir: Path) -> list[int]:
    """Versions that have a manifest file beside them (``model-NNNNNN.json``), ascending."""
    return _versions(models_dir, _SIDECAR_RE)


def read_manifest(models_dir: Path) -> dict[str, Any]:
    """The current manifest; ManifestError naming what is wrong."""
    return _read_manifest_file(Path(models_dir) / MANIFEST_NAME)


def read_sidecar(models_dir: Path, version: int) -> dict[str, Any]:
    """The manifest kept beside model ``version``; ManifestError naming what is
    wrong (also when it names another file or version than its own)."""
    p = Path(models_dir) / sidecar_name(version)
    man = _read_manifest_file(p)
    if man["model_file"] != model_file_name(version) or man["model_version"] != int(version):
        raise ManifestError(
            f"{p}: names {man['model_file']!r} version {man['model_version']}, "
            f"not its own {model_file_name(version)!r}"
        )
    return man


def _read_manifest_file(p: Path) -> dict[str, Any]:
    try:
        raw = read_capped(p, MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        raise ManifestError(f"{p}: no manifest") from None
    except OSError as e:  # too large, a symlink, a FIFO, unreadable
        raise ManifestError(f"{p}: {e}") from None
    try:
        man = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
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
    """One above every version seen (in the manifest, as a model file or as a
    manifest beside one): versions only grow."""
    seen = model_versions(models_dir) + sidecar_versions(models_dir)
    try:
        seen.append(read_manifest(models_dir)["model_version"])
    except ManifestError:
        pass
    return max(seen, default=0) + 1


def is_own(models_dir: Path, version: int, max_bytes: int) -> tuple[bool, str]:
    """Whether model ``version`` is the trainer's own: its manifest beside it
    names it, and the file (a regular file of at most ``max_bytes``) has the
    sha256 that manifest gives. Returns (own, why not)."""
    d = Path(models_dir)
    try:
        man = read_sidecar(d, version)
    except ManifestError as e:
        return False, f"no valid manifest beside it ({e})"
    try:
        data = read_capped(d / model_file_name(version), max_bytes)
    except OSError as e:
        return False, str(e)
    if hashlib.sha256(data).hexdigest() != man["sha256"]:
        return False, "sha256 differs from the manifest beside it"
    return True, ""


def clean_temporaries(models_dir: Path) -> list[str]:
    """Remove temporaries left by a killed writer; returns their names."""
    gone = []
    for p in Path(models_dir).iterdir():
        if p.name.startswith(_TMP_PREFIX):
            p.unlink(missing_ok=True)
            gone.append(p.name)
    return gone


def prune(
    models_dir: Path, keep: int, current_file: str, max_bytes: int = MAX_MODEL_BYTES
) -> dict[str, Any]:
    """Keep the newest ``keep`` of the trainer's own model files (and always
    ``current_file``); delete older own ones with their manifests; move every
    other file named like a model file or its manifest into ``set-aside/``.

    Own is ``is_own`` (``max_bytes`` bounds what is hashed). Returns
    ``{"deleted": [names], "set_aside": {name: reason}}``.
    """
    d = Path(models_dir)
    keep = max(1, int(keep))
    files = set(model_versions(d))
    sidecars = set(sidecar_versions(d))
    kept: list[int] = []
    deleted: list[str] = []
    aside: dict[str, str] = {}
    for v in sorted(files | sidecars, reverse=True):
        name, side = model_file_name(v), sidecar_name(v)
        if v not in files:
            aside[side] = "its model file is not there"
            continue
        own, why = is_own(d, v, max_bytes)
        if not own:
            aside[name] = why
            if v in sidecars:
                aside[side] = "beside a model file that is not the trainer's"
        elif len(kept) < keep or name == current_file:
            kept.append(v)
        else:
            (d / side).unlink(missing_ok=True)  # manifest first: never a manifest-less own file
            (d / name).unlink(missing_ok=True)
            deleted.append(name)
    for name, why in aside.items():
        _set_aside(d, name, why)
    return {"deleted": deleted, "set_aside": aside}


def _set_aside(d: Path, name: str, why: str) -> None:
    dest_dir = d / SET_ASIDE_DIR
    dest_dir.mkdir(exist_ok=True)
    dest = dest_dir / name
    n = 1
    while dest.exists() or dest.is_symlink():
        dest = dest_dir / f"{name}.{n}"
        n += 1
    try:
        os.replace(d / name, dest)
    except FileNotFoundError:
        return
    log.warning("model_file_set_aside", file=name, moved_to=str(dest), reason=why)


def _adopt_current(d: Path, max_bytes: int) -> None:
    """Give the current model a manifest beside it if it has none (a directory
    written before manifests were kept beside model files), so that it stays
    a fallback and is not set aside."""
    try:
        man = read_manifest(d)
    except ManifestError:
        return
    v = man["model_version"]
    if man["model_file"] != model_file_name(v) or (d / sidecar_name(v)).exists():
        return
    try:
        data = read_capped(d / man["model_file"], max_bytes)
    except OSError:
        return
    if hashlib.sha256(data).hexdigest() == man["sha256"]:
        write_atomic(d / sidecar_name(v), (json.dumps(man, indent=1) + "\n").encode())


def publish(
    models_dir: Path, model: Any, fields: dict[str, Any], keep: int = 5,
    max_bytes: int = MAX_MODEL_BYTES,
) -> tuple[dict[str, Any], Path]:
    """Write ``model`` as the next version, then its manifest beside it, then
    ``current.json``; prune old files (``prune``).

    ``fields`` must give feature_schema_version, feature_length, sample_count,
    positives (ints) and may add more (oob_score, training_s, ...). Returns the
    manifest and the model file's path. ValueError (nothing written) when the
    file would be larger than ``max_bytes``.
    """
    d = Path(models_dir)
    d.mkdir(parents=True, exist_ok=True)
    _adopt_current(d, max_bytes)
    version = next_version(d)
    data = sio.dumps(model, compression=zipfile.ZIP_DEFLATED, compresslevel=1)
    if len(data) > max_bytes:  # the daemon would refuse it: keep the current one
        raise ValueError(f"publish: model file of {len(data)} bytes, cap {max_bytes}")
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
    text = (json.dumps(manifest, indent=1) + "\n").encode()
    write_atomic(d / sidecar_name(version), text)
    write_atomic(d / MANIFEST_NAME, text)
    prune(d, keep, name, max_bytes)
    return manifest, d / name
