"""The GRBL emulator on its own, through a plain pyserial port: the device
behaviour interface.md and the 1.1h sources describe, in both firmwares."""

from __future__ import annotations

import time

import pytest
import serial
from realtime import running

from drivers.emulators.grbl import GrblEmulator, is_motion
from drivers.emulators.standin import KinematicCell

pytestmark = pytest.mark.timeout(60)
FAST = {24: 6000.0, 25: 30000.0, 26: 10}


class Port:
    """The host side: write bytes, read lines until one matches."""

    def __init__(self, path: str) -> None:
        self.ser = serial.serial_for_url(path, do_not_open=True, baudrate=115200, timeout=0.02)
        self.ser.dsrdtr = self.ser.rtscts = False
        self.ser.open()
        self.buf = b""
        self.lines: list[str] = []

    def write(self, data: bytes) -> None:
        self.ser.write(data)

    def read(self, seconds: float) -> list[str]:
        end = time.monotonic() + seconds
        out: list[str] = []
        while time.monotonic() < end:
            self.buf += self.ser.read(4096)
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                if line.strip():
                    out.append(line.decode("latin-1").strip())
        self.lines += out
        return out

    def until(self, pred, seconds: float = 5.0) -> list[str]:
        end = time.monotonic() + seconds
        got: list[str] = []
        while time.monotonic() < end:
            got += self.read(0.02)
            if any(pred(ln) for ln in got):
                return got
        raise AssertionError(f"not seen within {seconds} s; got {got[-10:]}")

    def status(self) -> str:
        self.write(b"?")
        return [ln for ln in self.until(lambda ln: ln.startswith("<")) if ln.startswith("<")][-1]

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def cell():
    world = KinematicCell()
    world.gantry.position.update({"x": 0.1, "y": 1.3, "z": 0.6, "yaw": -2.8})
    with running(world):
        yield world


def boot(cell, firmware="grbl", **kw) -> tuple[GrblEmulator, Port]:
    emu = GrblEmulator(cell, firmware=firmware, boot_delay=0.2,
                       settings={**FAST, **kw.pop("settings", {})}, **kw)
    emu.start()
    port = Port(emu.port)
    port.until(lambda ln: ln.startswith("Grbl"))
    return emu, port


def home(port: Port) -> None:
    port.write(b"$H\n")
    port.until(lambda ln: ln == "ok", 20)


def test_banners_axes_and_the_a_word(cell):
    emu, p = boot(cell, "grbl")
    assert "Grbl 1.1h ['$' for help]" in p.lines
    assert "[MSG:'$H'|'$X' to unlock]" in p.lines            # homing lock at power-up
    p.write(b"G0X1\n")
    assert p.until(lambda ln: ln.startswith("error"))[-1] == "error:9"
    home(p)
    p.write(b"G53G1X-100A10F1000\n")
    assert p.until(lambda ln: ln.startswith(("ok", "error")))[-1] == "error:20"
    st = p.status()
    assert st.startswith("<Idle|MPos:") and st.split("|")[1].count(",") == 2   # 3 axes
    p.close()
    emu.stop()
    emu, p = boot(cell, "grblhal")
    assert "GrblHAL 1.1f ['$' or '$HELP' for help]" in p.lines
    p.write(b"$I\n")
    assert "[AXS:4:XYZA]" in p.until(lambda ln: ln == "ok")
    home(p)
    p.write(b"G53G1X-100A-10F1000\n")
    assert p.until(lambda ln: ln.startswith(("ok", "error")))[-1] == "ok"
    st = p.status()
    assert st.startswith("<") and "|Bf:" in st and st.split("|")[1].count(",") == 3
    p.close()
    emu.stop()


@pytest.mark.parametrize("mask,flip", [(1, 0), (3, 2)])
def test_homing_is_silent_and_leaves_negative_machine_space(cell, mask, flip):
    emu, p = boot(cell, settings={23: mask, 3: flip})
    p.write(b"$H\n")
    t0 = time.monotonic()
    seen: list[str] = []
    while "ok" not in seen:
        p.write(b"?")
        seen += p.read(0.1)
        assert time.monotonic() - t0 < 20
    reports = [ln for ln in seen if ln.startswith("<") and not ln.startswith("<Alarm|")]
    assert len(reports) == 1 and reports[0].startswith("<Idle|")   # answered after the cycle
    assert seen.index(reports[0]) < seen.index("ok")
    assert sum(ln.startswith("<Alarm|") for ln in seen) <= 1    # one '?' before $H ran
    mpos = emu.machine_position()
    assert max(mpos) == pytest.approx(-2.0) and all(v <= 0 for v in mpos)
    x_switch_low = mask & 1
    assert mpos[0] == pytest.approx(-1900.0 + 2.0 if x_switch_low else -2.0)
    with cell.lock:
        y = cell.gantry.position["y"]
    assert y == pytest.approx(1.5 - 0.002)                 # the switch side, pulled off
    p.close()
    emu.stop()


def test_grblhal_can_report_while_homing(cell):
    emu, p = boot(cell, "grblhal", settings={10: 511 | (1 << 12)})
    p.write(b"$H\n")
    seen: list[str] = []
    while "ok" not in seen:
        p.write(b"?")
        seen += p.read(0.1)
    assert sum(ln.startswith("<Home|") for ln in seen) >= 3
    p.close()
    emu.stop()


def test_a_switch_in_the_wrong_direction_is_alarm_9(cell):
    emu, p = boot(cell, settings={23: 4, 132: 50.0})   # Z toward machine -: away from it
    p.write(b"$H\n")
    assert "ALARM:9" in p.until(lambda ln: ln.startswith("ALARM"), 10)
    p.close()
    emu.stop()


def test_feed_hold_decelerates_then_reset_keeps_position(cell):
    emu, p = boot(cell)
    home(p)
    p.write(b"G53G1X-200F60000\n")                     # 1 m/s, 10 m/s^2 along x
    p.until(lambda ln: ln == "ok")
    time.sleep(0.4)
    p.write(b"!")
    t0 = time.monotonic()
    states = []
    while not states or states[-1] != "Hold:0":
        states.append(p.status()[1:].split("|")[0])
        assert time.monotonic() - t0 < 2
    held = time.monotonic() - t0
    states = [st for st in states if st != "Run"]       # a report the hold had not reached
    assert states[0] == "Hold:1" and 0.05 < held < 0.5   # v / a = 0.1 s plus reporting
    before = emu.machine_position()
    p.write(b"\x18")
    got = p.until(lambda ln: ln.startswith("Grbl"))
    assert not any(ln.startswith("ALARM") for ln in got)
    assert p.status().startswith("<Idle|") and emu.machine_position() == before and emu.homed
    p.close()
    emu.stop()


def test_reset_while_holding_or_running_is_alarm_3(cell):
    emu, p = boot(cell)
    home(p)
    p.write(b"G53G1X-200F60000\n")
    time.sleep(0.4)
    p.write(b"!\x18")                                   # a reset during Hold:1
    got = p.until(lambda ln: ln.startswith("[MSG:"))
    assert "ALARM:3" in got and not emu.homed
    assert p.status().startswith("<Alarm|")
    p.write(b"G53G0X-10\n")
    assert p.until(lambda ln: ln.startswith(("ok", "error")))[-1] == "error:9"
    p.write(b"$X\n")
    assert p.until(lambda ln: ln == "ok")[-2] == "[MSG:Caution: Unlocked]"
    p.close()
    emu.stop()


def test_soft_limit_holds_the_cycle_then_locks_until_reset(cell):
    emu, p = boot(cell)
    home(p)
    p.write(b"G53G1X-300F30000\n")
    p.until(lambda ln: ln == "ok")
    p.write(b"G53G1X10F30000\n")                       # outside [-1900, 0]
    got = p.until(lambda ln: ln == "[MSG:Reset to continue]", 5)
    assert "ALARM:2" in got
    assert -1898.0 < emu.machine_position()[0] < -300.0  # held before the end
    p.write(b"?$X\n")
    assert p.read(0.4) == []                            # nothing answered, not even '?'
    p.write(b"\x18")
    got = p.until(lambda ln: ln.startswith("[MSG:"))
    assert "[MSG:'$H'|'$X' to unlock]" in got           # the $X sent before was flushed
    assert emu.homed                                    # ALARM:2 keeps the position
    p.close()
    emu.stop()


def test_realtime_bytes_are_picked_out_of_a_line(cell):
    emu, p = boot(cell)
    home(p)
    p.write(b"G53G1X-1?0\x850F3\x9100000\n")          # '?', jog cancel, an override inside
    got = p.until(lambda ln: ln == "ok")
    assert any(ln.startswith("<") for ln in got)
    assert emu.received[-1].line == "G53G1X-100F300000" and emu.received[-1].motion
    p.write(b"G4P0.01\n")
    p.until(lambda ln: ln == "ok")
    assert emu.machine_position()[0] == pytest.approx(-100.0)
    assert [b for _, b in emu.realtime][-3:] == [0x3F, 0x85, 0x91]
    p.close()
    emu.stop()


def test_rx_buffer_overflow_loses_bytes(cell):
    emu, p = boot(cell)
    p.write(b"$H\n")
    time.sleep(0.1)                                     # the main loop is busy homing
    p.write(b"G21\n" * 50)                              # 200 bytes into a 128-byte ring
    time.sleep(0.2)
    assert emu.rx_dropped == 200 - 128
    got: list[str] = []
    end = time.monotonic() + 20
    while got.count("ok") < 33 and time.monotonic() < end:
        got += p.read(0.1)
    time.sleep(0.3)
    got += p.read(0.2)
    assert got.count("ok") == 1 + 128 // 4              # $H and the 32 lines that fit
    p.close()
    emu.stop()


def test_boot_drops_input_and_opening_the_port_resets(cell):
    emu = GrblEmulator(cell, boot_delay=0.5)
    emu.start()
    time.sleep(0.7)
    resets = emu.resets
    p = Port(emu.port)
    p.write(b"?")
    time.sleep(0.1)
    assert emu.boot_dropped == 1 and p.read(0.2) == []
    p.until(lambda ln: ln.startswith("Grbl"), 2)
    assert emu.resets == resets + 1
    assert p.status().startswith("<Alarm|MPos:0.000,0.000,0.000|")   # zeroed where it stood
    p.close()
    emu.stop()


def test_jogging(cell):
    emu, p = boot(cell)
    home(p)
    p.write(b"$J=G91X50F60000\n")
    p.until(lambda ln: ln == "ok")
    assert p.status().startswith("<Jog|")
    p.write(b"G0X-1\n")
    assert p.until(lambda ln: ln.startswith(("ok", "error")))[-1] == "error:9"
    time.sleep(0.3)
    p.write(b"$J=G53X10F1000\n")                       # outside machine space
    assert p.until(lambda ln: ln.startswith(("ok", "error")))[-1] == "error:15"
    p.write(b"$J=G53X-100F30000\n")
    p.until(lambda ln: ln == "ok")
    time.sleep(0.2)
    p.write(b"\x85")                                   # jog cancel: decelerate, flush, Idle
    t0 = time.monotonic()
    while not p.status().startswith("<Idle|"):
        assert time.monotonic() - t0 < 2
    assert emu.machine_position()[0] < -200.0           # stopped short of -100
    assert [r.motion for r in emu.received[-3:]] == [True, True, True]
    p.close()
    emu.stop()


def test_status_report_fields_follow_the_mask_and_counters(cell):
    emu, p = boot(cell, settings={10: 2}, work_offset={"X": -100.0, "Y": 0.0, "Z": 5.0})
    first, second = p.status(), p.status()
    assert first.startswith("<Alarm|WPos:100.000,0.000,-5.000|Bf:15,128|FS:0,0|WCO:")
    assert "|Ov:100,100,100" in second and "WCO" not in second
    later = [p.status() for _ in range(9)]
    assert sum("WCO:" in s for s in later) == 1         # every 10 reports when idle
    p.close()
    emu.stop()


def test_motion_lines_are_marked():
    for line, motion in (("G53G1X1F10", True), ("G0 X1", True), ("g1x2", True),
                         ("$H", True), ("$J=G91X1F10", True), ("G4P0.01", False),
                         ("G21", False), ("G90", False), ("$X", False), ("G38.2Z-1", False),
                         ("G2X1Y1I1", True), ("G03X0", True), ("(G1)G4P1", False)):
        assert is_motion(line) is motion, line


def test_gantry_model_lines_and_decelerations_stay_straight():
    from drivers.sim.kinematics import GantryModel

    g = GantryModel()
    g.position.update(x=0.0, y=0.0)
    u = (2 / 5 ** 0.5, 1 / 5 ** 0.5)                   # the line to (1.0, 0.5)
    t = g.move_axes({"x": 1.0, "y": 0.5}, {"x": 1.0 * u[0], "y": 1.0 * u[1]},
                    {"x": 4.0 * u[0], "y": 4.0 * u[1]})
    assert t == pytest.approx(5 ** 0.5 / 2 / 1.0 + 1.0 / 4.0)   # L / v + v / a
    for _ in range(40):
        g.step(0.01)
        assert g.position["x"] == pytest.approx(2 * g.position["y"])
    v = g.velocity()["x"] / u[0]
    stop = g.decelerate({"x": 4.0 * u[0], "y": 4.0 * u[1]})
    assert stop == pytest.approx(v / 4.0)
    x0 = g.position["x"]
    while g.moving:
        g.step(0.005)
        assert g.position["x"] == pytest.approx(2 * g.position["y"])
    assert g.position["x"] - x0 == pytest.approx(v * v / 8.0 * u[0], rel=1e-6)
