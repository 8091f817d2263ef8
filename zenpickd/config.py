"""Daemon configuration: pydantic models read from TOML.

Unknown keys and bad values are refused at start with a message that names
the key (as a dotted path) and the value. Units are SI (metres, seconds,
radians) unless a key's name says otherwise.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)


class ConfigError(ValueError):
    """A configuration file could not be used; the message names key and value."""


def _env_dir(var: str, default: str) -> Path:
    """systemd passes StateDirectory=/RuntimeDirectory= in these variables."""
    value = os.environ.get(var, "")
    return Path(value.split(":")[0]) if value else Path(default)


class _Strict(BaseModel):
    # numbers must be finite: inf and nan are refused for every float key
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CellConfig(_Strict):
    name: str = "cell"
    mode: Literal["continuous", "clean"] = "continuous"
    state_dir: Path = Field(
        default_factory=lambda: _env_dir("STATE_DIRECTORY", "/var/lib/zenpickd")
    )
    runtime_dir: Path = Field(
        default_factory=lambda: _env_dir("RUNTIME_DIRECTORY", "/run/zenpickd")
    )
    autostart: bool = False
    """Start picking as soon as the cell is ready (sim and demos); a real cell
    waits for ``zenpickctl start``."""
    max_picks: int = Field(default=0, ge=0)
    """Stop picking after this many attempts (0 = never); the daemon exits
    afterwards when ``exit_when_done`` is set."""
    exit_when_done: bool = False
    exit_on_fault: bool = False
    """Exit (code 1) instead of waiting in FAULT: for unattended experiments."""
    calibration_file: Path | None = None
    """Defaults to ``state_dir/calibration.json``."""


class GridConfig(_Strict):
    x0: float = 0.0
    y0: float = 0.0
    cell: float = Field(default=0.005, gt=0.0, le=0.05)
    nx: int = Field(default=300, ge=8)
    ny: int = Field(default=200, ge=8)


class GripperGeometryConfig(_Strict):
    finger_length: float = Field(default=0.35, gt=0.0)
    max_opening: float = Field(default=0.30, gt=0.0)
    finger_thickness: float = Field(default=0.02, gt=0.0)
    finger_width: float = Field(default=0.06, gt=0.0)


class DeviceConfig(_Strict):
    """A device: which backend, and that backend's own options (forwarded to
    its constructor, which refuses unknown ones by name)."""

    backend: str = "sim"
    options: dict[str, Any] = Field(default_factory=dict)


class TravelConfig(_Strict):
    """Software travel limits, [min, max] per axis: m (yaw: rad), gantry frame."""

    x: tuple[float, float] = (-0.2, 1.7)
    y: tuple[float, float] = (-0.1, 1.5)
    z: tuple[float, float] = (0.0, 0.8)
    yaw: tuple[float, float] = (-3.141592653589793, 3.141592653589793)

    @model_validator(mode="after")
    def _ordered(self) -> TravelConfig:
        for ax in ("x", "y", "z", "yaw"):
            lo, hi = getattr(self, ax)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"travel.{ax} = [{lo}, {hi}]: need finite min < max")
        return self


class GantryConfig(DeviceConfig):
    v_xy: float = Field(default=2.0, gt=0.0)
    a_xy: float = Field(default=10.0, gt=0.0)
    v_z: float = Field(default=1.5, gt=0.0)
    a_z: float = Field(default=10.0, gt=0.0)
    v_yaw: float = Field(default=6.0, gt=0.0)
    a_yaw: float = Field(default=30.0, gt=0.0)
    safe_z: float = Field(default=0.45, gt=0.0)
    """Travel height above the belt, metres."""
    chute: tuple[float, float, float] = (0.75, 1.3, 0.45)
    """Gantry (x, y, z) above the chute where objects are released."""
    chute_mouth: tuple[float, float, float, float] | None = None
    """The chute's mouth (x0, x1, y0, y1, m, gantry frame; the part within the
    gantry's travel): an object released anywhere over it falls in. Set, the
    release is over its point nearest the grasp, ``picking.chute_margin`` inside
    its edges, at ``chute``'s z; unset, over ``chute``."""
    park: tuple[float, float, float] = (0.75, 1.3, 0.6)
    home_timeout: float = Field(default=60.0, gt=0.0)
    travel: TravelConfig = Field(default_factory=lambda: TravelConfig())
    """Software travel limits per axis, checked before every move on every backend."""
    home_on_start: bool = False
    """Home when the daemon starts. Off on a real cell (a person homes with
    ``zenpickctl home`` or ``start``, after looking at the cell); on in the sim."""


MIN_CAL_POINTS, MAX_CAL_POINTS = 20, 400


class CalibrationConfig(_Strict):
    """The calibration volume: sphere-centre positions on a 3-D grid (gantry frame, m).
    Ranges left out derive from ``[grid]`` (10 % inside each side) and ``[gantry.travel]``."""

    points: int = Field(default=60, ge=MIN_CAL_POINTS, le=MAX_CAL_POINTS)
    x_range: tuple[float, float] | None = None
    y_range: tuple[float, float] | None = None
    z_range: tuple[float, float] = (0.05, 0.35)
    sphere_radius: float = Field(default=0.025, gt=0.0, le=0.1)


class SimConfig(_Strict):
    seed: int = 0
    objects_file: Path | None = None
    objects: int | None = Field(default=None, ge=0)
    """Override the object-mix file's count."""
    world: dict[str, Any] = Field(default_factory=dict)
    """Extra WorldConfig fields, forwarded by name."""
    compute_latency: float | None = Field(default=None, ge=0.0)
    """Charged on the sim clock for each capture and plan (s); None: the measured
    wall time (the honest clock); 0: free, the old count, only for comparison."""
    camera_fps: float = Field(default=30.0, ge=0.0)
    """The sim camera's frame rate: a capture waits for the next frame (0: none)."""


class PickingConfig(_Strict):
    n_sample: int = Field(default=200, ge=1)
    n_angles: int = Field(default=16, ge=2)
    low_score: float = Field(default=0.1, ge=0.0, le=1.0)
    """Below this best score nothing is worth picking (but see p_low)."""
    low_score_rel: float = Field(default=0.5, ge=0.0, le=1.0)
    """...nor below this times the model's training success share."""
    p_low: float = Field(default=0.05, ge=0.0, le=1.0)
    """Chance of trying a best handle that is not worth picking anyway."""
    slip_opening: float = Field(default=0.012, ge=0.0)
    """An opening below this during lift or throw means the object slipped (m)."""
    approach_clearance: float = Field(default=0.0, ge=0.0)
    """A stop this far above the handle before the descent (m); 0 = descend
    from the travel height in one move."""
    release_dwell: float = Field(default=0.1, ge=0.0)
    """Wait at the chute after the release command before leaving (s)."""
    blend: float = Field(default=0.05, ge=0.0, le=0.3)
    """Zone radius of the corners passed without stopping (m): the climb into the
    travel, the lift into the carry, the approach into the descent when the
    fingers are open in time; 0: stop at every corner."""
    prefetch: bool = True
    """Capture and plan the next pick while carrying (the gripper out of view)."""
    max_frame_age: float = Field(default=1.5, gt=0.0)
    """A prefetched plan whose frame is older (s) is planned again."""
    replan_radius: float = Field(default=0.15, ge=0.0)
    """A prefetched handle within this distance (m) of the last grasp is planned again."""
    finger_speed: float = Field(default=0.5, gt=0.0)
    """The slowest opening speed of the fingers (m/s), to predict when they are open."""
    lift_height: float = Field(default=0.40, gt=0.0)
    follow_pile: bool = True
    """Over the grid, approach at the height of the pile under the path plus
    pile_clearance instead of gantry.safe_z (outside the grid: safe_z)."""
    pile_clearance: float = Field(default=0.08, ge=0.02)
    """Height (m) the closed tips keep over the highest cell under the approach
    (a shadow counts at its highest possible height)."""
    pile_margin: float = Field(default=0.05, ge=0.0)
    """Added to the open gripper's footprint radius (m) where the approach reads
    the heightmap (the belt's travel meanwhile, noise)."""
    chute_margin: float = Field(default=0.15, ge=0.0)
    """How far inside the edges of gantry.chute_mouth the release is (m)."""
    memory_size: int = Field(default=0, ge=0, le=100)
    """Failed grasps remembered (0: none): candidates within memory_radius of
    one, where the belt has carried it, score memory_penalty less."""
    memory_radius: float = Field(default=0.03, gt=0.0)
    memory_penalty: float = Field(default=0.5, ge=0.0, le=1.0)
    memory_s: float = Field(default=30.0, gt=0.0)
    """A failed grasp is forgotten after this long (s of the cell's clock)."""
    release_gap: float = Field(default=0.05, ge=0.02)
    """Without the next handle's opening, the release opens this much wider than
    the fingers closed (m): enough to let go, little to close again."""
    belt_speed: float = Field(default=0.05, ge=0.0)
    """Belt speed in continuous mode, m/s."""
    clean_advance: float = Field(default=0.15, gt=0.0)
    """Belt advance in clean mode when nothing worth picking remains, metres."""
    empty_wait: float = Field(default=1.0, gt=0.0)
    """Wait before looking again when there is no material (s)."""
    phase_timeout: float = Field(default=10.0, gt=0.0)
    """Upper bound of every motion phase (s)."""
    seed: int = 0
    use_unknown: bool = False
    """Add the unknown-mask slices as features (the paper's shadow fix)."""
    cascade: bool = False
    """With a model, score every closed handle through the cascade: a cheap
    score on all, full features and the model for the best cascade_top and
    50 more drawn by weight (docs/perception.md, "The cascade")."""
    cascade_top: int = Field(default=200, ge=1, le=5000)
    """Handles the cascade scores in full, best by the cheap score."""


class FramesConfig(_Strict):
    """The check every depth frame passes before it is planned on
    (``zenpickd.perception.frames``): readings outside [min_range, max_range] m
    are invalid; a frame with less than ``min_valid`` valid pixels, or of another
    size than the calibration's, is refused (no plan, no attempt stored);
    ``fault_after`` refused frames in a row are a safe stop."""

    min_range: float = Field(default=0.4, gt=0.0)
    max_range: float = Field(default=4.0, gt=0.0, lt=100.0)
    min_valid: float = Field(default=0.3, gt=0.0, le=1.0)
    max_unknown: float = Field(default=0.5, gt=0.0, le=1.0)
    """The most of the grid a usable frame may leave unknown (the sim: 1 % on an empty
    belt, 16 % under a dense 80-object pile)."""
    fault_after: int = Field(default=50, ge=1)

    @model_validator(mode="after")
    def _range(self) -> FramesConfig:
        if not self.min_range < self.max_range:
            raise ValueError(f"frames.min_range {self.min_range} must be < frames.max_range "
                             f"{self.max_range}")
        return self


class DiskConfig(_Strict):
    """Free space on the state directory's file system (bytes): below ``warn_free``
    status warns; below ``pause_free`` picking pauses at its next safe point and
    will not start or resume, before the attempt store can fail."""

    warn_free: int = Field(default=2 * 1024**3, ge=0)
    pause_free: int = Field(default=512 * 1024**2, ge=0)
    period: float = Field(default=10.0, gt=0.0)

    @model_validator(mode="after")
    def _order(self) -> DiskConfig:
        if self.pause_free > self.warn_free:
            raise ValueError(f"disk.pause_free {self.pause_free} must be <= disk.warn_free "
                             f"{self.warn_free}")
        return self


class LearningConfig(_Strict):
    schedule: Literal["interval", "every-n", "never"] = "interval"
    interval: float = Field(default=10.0, gt=0.0)
    """Seconds of the daemon's clock between training rounds."""
    every_n: int = Field(default=100, ge=1)
    min_samples: int = Field(default=20, ge=2)
    min_per_class: int = Field(default=3, ge=1)
    keep_models: int = Field(default=5, ge=1)
    max_model_bytes: int = Field(default=32 * 1024**2, ge=1024**2)
    """Largest model file (on disk and unpacked) the daemon loads and the trainer
    publishes; refused before a byte is unpacked."""
    max_model_members: int = Field(default=2048, ge=16)
    """Most members a model archive may have."""
    lockstep: bool = False
    """Pause picking while a round trains (for simulated clocks, which run
    faster than the trainer)."""


SOCKET_MODES = (0o600, 0o660)
UNIX_PATH_MAX = 107
"""Longest AF_UNIX socket path in bytes (sun_path holds 108 with its NUL)."""


class ControlConfig(_Strict):
    """The control socket and the limits that keep any client from exhausting the
    daemon (see docs/operations.md, "The control socket's limits")."""

    socket: Path | None = None
    """Defaults to ``runtime_dir/zenpickd.sock``."""
    mode: int = 0o660
    """Socket file mode: 0o600 (the daemon's user only) or 0o660 (and its group)."""
    max_connections: int = Field(default=64, ge=1, le=512)
    """Open connections at most; at the cap the longest-waiting client is closed
    for a newcomer, or the newcomer is refused when every connection is busy."""
    idle_timeout: float = Field(default=60.0, gt=0.0, le=3600.0)
    """A connection with no request for this long is closed (s)."""
    read_timeout: float = Field(default=10.0, gt=0.0, le=600.0)
    """A request line must be complete this long after its first byte (s)."""
    write_timeout: float = Field(default=10.0, gt=0.0, le=600.0)
    """A client that does not take a reply for this long is closed (s)."""
    line_limit: int = Field(default=4096, ge=1024, le=1 << 24)
    """Longest request line, bytes."""
    max_depth: int = Field(default=32, ge=2, le=200)
    """Deepest nesting of arrays and objects in a request."""
    log_interval: float = Field(default=10.0, gt=0.0, le=3600.0)
    """Refusals of one kind are logged at most once per interval (s), with a count."""

    @field_validator("socket")
    @classmethod
    def _socket(cls, v: Path | None) -> Path | None:
        if v is not None and len(os.fsencode(v)) > UNIX_PATH_MAX:
            raise ValueError(f"{len(os.fsencode(v))} bytes: AF_UNIX allows {UNIX_PATH_MAX}")
        return v

    @field_validator("mode", mode="before")
    @classmethod
    def _mode(cls, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v not in SOCKET_MODES:
            shown = oct(v) if isinstance(v, int) and not isinstance(v, bool) else repr(v)
            raise ValueError(f"{shown} is not an allowed socket mode: use 0o600 or 0o660 "
                             "(TOML octal)")
        return v


class WatchdogConfig(_Strict):
    lag_warn: float = Field(default=0.2, gt=0.0)
    """Event-loop lag that gets logged (s)."""
    lag_fault: float = Field(default=2.0, gt=0.0)
    """Lag at which the watchdog stops being fed (s)."""


class Config(_Strict):
    cell: CellConfig = Field(default_factory=CellConfig)
    grid: GridConfig = Field(default_factory=GridConfig)
    gripper_geometry: GripperGeometryConfig = Field(default_factory=GripperGeometryConfig)
    camera: DeviceConfig = Field(default_factory=DeviceConfig)
    gantry: GantryConfig = Field(default_factory=GantryConfig)
    gripper: DeviceConfig = Field(default_factory=DeviceConfig)
    plc: DeviceConfig = Field(default_factory=DeviceConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    picking: PickingConfig = Field(default_factory=PickingConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    frames: FramesConfig = Field(default_factory=FramesConfig)
    disk: DiskConfig = Field(default_factory=DiskConfig)
    learning: LearningConfig = Field(default_factory=LearningConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    watchdog: WatchdogConfig = Field(default_factory=WatchdogConfig)
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    @model_validator(mode="after")
    def _check(self) -> Config:
        g = self.gripper_geometry
        if g.max_opening >= 2 * g.finger_length:
            raise ValueError(
                f"gripper_geometry.max_opening = {g.max_opening}: must be < 2 x "
                f"gripper_geometry.finger_length = {2 * g.finger_length}"
            )
        _check_geometry(self)
        return self

    def calibration_volume(self) -> dict[str, tuple[float, float]]:
        """x/y/z ranges of the calibration grid (m), configured or derived."""
        c, gr, tr = self.calibration, self.grid, self.gantry.travel

        def inside(lo: float, hi: float, t: tuple[float, float]) -> tuple[float, float]:
            m = 0.1 * (hi - lo)
            return max(lo + m, t[0]), min(hi - m, t[1])

        x = c.x_range or inside(gr.x0, gr.x0 + gr.nx * gr.cell, tr.x)
        y = c.y_range or inside(gr.y0, gr.y0 + gr.ny * gr.cell, tr.y)
        return {"x_range": tuple(x), "y_range": tuple(y), "z_range": tuple(c.z_range)}

    @property
    def socket_path(self) -> Path:
        return self.control.socket or self.cell.runtime_dir / "zenpickd.sock"

    @property
    def calibration_path(self) -> Path:
        return self.cell.calibration_file or self.cell.state_dir / "calibration.json"

    @property
    def db_path(self) -> Path:
        return self.cell.state_dir / "attempts.sqlite"

    @property
    def models_dir(self) -> Path:
        return self.cell.state_dir / "models"


def _check_geometry(cfg: Config) -> None:
    """Every pose the daemon will command from config lies inside the gantry's
    travel, and the grid lies under it; ValueError naming the key and the limit."""
    tr, gc = cfg.gantry.travel, cfg.gantry

    def inside(key: str, axis: str, v: float) -> None:
        lo, hi = getattr(tr, axis)
        if not lo <= v <= hi:
            raise ValueError(f"{key} = {v:g}: outside gantry.travel.{axis} [{lo:g}, {hi:g}]")

    for key in ("chute", "park"):
        for axis, v in zip(("x", "y", "z"), getattr(gc, key), strict=True):
            inside(f"gantry.{key}.{axis}", axis, v)
    inside("gantry.safe_z", "z", gc.safe_z)
    if gc.chute_mouth is not None:
        x0, x1, y0, y1 = gc.chute_mouth
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"gantry.chute_mouth = {list(gc.chute_mouth)}: need x0 < x1, y0 < y1")
        for i, (axis, v) in enumerate(zip("xxyy", gc.chute_mouth, strict=True)):
            inside(f"gantry.chute_mouth[{i}]", axis, v)
    inside("picking.lift_height", "z", cfg.picking.lift_height)
    gr = cfg.grid
    for axis, lo, n in (("x", gr.x0, gr.nx), ("y", gr.y0, gr.ny)):
        hi = lo + n * gr.cell
        t = getattr(tr, axis)
        if lo < t[0] - 1e-9 or hi > t[1] + 1e-9:
            raise ValueError(f"grid: {axis} from {lo:g} to {hi:g} m is not under "
                             f"gantry.travel.{axis} [{t[0]:g}, {t[1]:g}]")
    for key, (lo, hi) in cfg.calibration_volume().items():
        axis = key[0]
        if not lo < hi:
            raise ValueError(f"calibration.{key} = [{lo:g}, {hi:g}]: need min < max")
        inside(f"calibration.{key}[0]", axis, lo)
        inside(f"calibration.{key}[1]", axis, hi)
    # z_range holds sphere centres: the gantry goes radius + 5 mm higher (the sphere
    # hangs below the closed tips), and the sphere's bottom stays 1 cm above the belt
    r = cfg.calibration.sphere_radius
    zlo, zhi = cfg.calibration.z_range
    if zhi + r + 0.005 > tr.z[1] + 1e-9:
        raise ValueError(f"calibration.z_range[1] = {zhi:g}: the gantry would go to "
                         f"{zhi + r + 0.005:g} m (sphere radius + 5 mm above), over "
                         f"gantry.travel.z {tr.z[1]:g}")
    if zlo - r < 0.01 - 1e-9:
        raise ValueError(f"calibration.z_range[0] = {zlo:g}: the sphere's bottom would be "
                         f"{zlo - r:.3f} m above the belt, need >= 0.01 m")


def _describe(err: ValidationError, data: dict) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        value = e.get("input")
        if e["type"] == "extra_forbidden":
            lines.append(f"unknown key {loc!r} (value {value!r})")
        elif not loc:      # a rule across keys: its message names them (not the whole config)
            lines.append(str(e["msg"]).removeprefix("Value error, "))
        else:
            lines.append(f"{loc} = {value!r}: {e['msg']}")
    return "; ".join(lines)


def parse(data: dict, source: str = "<config>", overrides: dict | None = None) -> Config:
    """Validate a config mapping; relative paths resolve against ``source``'s folder."""
    if overrides:
        data = merge(data, overrides)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: {_describe(err, data)}") from None
    return cfg


def load(path: str | os.PathLike, overrides: dict | None = None) -> Config:
    """Read and validate a TOML config file; raise ConfigError naming key and value."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not a config file") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the config file: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from None
    data = _resolve_paths(data, p.parent)
    return parse(data, str(p), overrides)


_PATH_KEYS = {
    ("cell", "state_dir"), ("cell", "runtime_dir"), ("cell", "calibration_file"),
    ("sim", "objects_file"), ("control", "socket"),
}


def _resolve_paths(data: dict, base: Path) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for sec, key in _PATH_KEYS:
        v = out.get(sec, {}).get(key) if isinstance(out.get(sec), dict) else None
        if isinstance(v, str) and v and not os.path.isabs(v):
            out[sec][key] = str((base / v).resolve())
    return out


def parse_override(item: str) -> dict:
    """``"cell.mode=clean"`` -> ``{"cell": {"mode": "clean"}}``; the value is read
    as TOML (numbers, booleans, arrays, quoted strings) or else taken as a string."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {item!r}: expected KEY=VALUE")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def merge(a: dict, b: dict) -> dict:
    """``b`` laid over ``a``, tables merged key by key."""
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out
