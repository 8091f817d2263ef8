"""systemd/zenpickd.service passes `systemd-analyze verify` without warnings."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "zenpickd.service"

pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                reason="systemd-analyze not installed")


def _verify(unit_text: str, root: Path) -> str:
    """Install the unit, the path it names and systemd's own units in a temp root."""
    sysunits = Path("/lib/systemd/system")
    (root / "usr/lib/systemd").mkdir(parents=True, exist_ok=True)
    if not (root / "usr/lib/systemd/system").exists():
        shutil.copytree(sysunits, root / "usr/lib/systemd/system", symlinks=True)
    exe = None
    for line in unit_text.splitlines():
        if line.startswith("ExecStart="):
            exe = line.split("=", 1)[1].split()[0]
    assert exe, "unit has no ExecStart"
    target = root / exe.lstrip("/")
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text("#!/bin/sh\n")
    target.chmod(0o755)
    (root / "etc/systemd/system").mkdir(parents=True, exist_ok=True)
    (root / "etc/systemd/system/zenpickd.service").write_text(unit_text)
    r = subprocess.run(["systemd-analyze", "verify", f"--root={root}",
                        "/etc/systemd/system/zenpickd.service"],
                       capture_output=True, text=True, timeout=60)
    return (r.stdout + r.stderr).strip() + ("" if r.returncode == 0 else f"\nrc={r.returncode}")


def test_unit_verifies_clean(tmp_path):
    out = _verify(UNIT.read_text(), tmp_path)
    assert out == "", out


def test_verify_catches_a_broken_unit(tmp_path):
    broken = UNIT.read_text().replace("Type=notify", "Type=notify\nProtectSystem=sometimes")
    assert "protect system value" in _verify(broken, tmp_path)


def test_unit_has_the_required_settings():
    text = UNIT.read_text()
    for needle in ("Type=notify", "WatchdogSec=", "StateDirectory=zenpickd",
                   "RuntimeDirectory=zenpickd", "ProtectSystem=strict", "NoNewPrivileges=yes",
                   "User=zenpick", "AF_CAN",
                   # an exit 2 (unusable config) is final: no restart loop every 5 s
                   "RestartPreventExitStatus=2"):
        assert needle in text, needle
