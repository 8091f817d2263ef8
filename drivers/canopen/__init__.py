"""Shared CANopen bits: CiA 402 state machine words, EDS paths, bus set-up.

Used by the CANopen gantry and gripper drivers and by their emulators, so
both sides read the same object dictionaries and the same bit layouts.
``device``: the device side of CiA 301 (for emulated nodes); ``udpbus``: a
CAN bus across processes on loopback (``interface = "udp_relay"``).
"""

from __future__ import annotations

from pathlib import Path

EDS_DIR = Path(__file__).resolve().parent.parent / "eds"
AXIS_EDS = EDS_DIR / "cia402_axis.eds"
IO_EDS = EDS_DIR / "cia401_io.eds"

# Function codes (COB-ID = base + node id)
EMCY = 0x080
SYNC = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
HEARTBEAT = 0x700

NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_BOOTUP = 0x00


def connect_network(**bus):
    """A connected ``canopen.Network`` on python-can ``bus`` options
    (``interface``, ``channel``, ...); ``interface="udp_relay"`` is the
    loopback relay bus of ``drivers.canopen.udpbus`` (drives in other
    processes)."""
    import canopen

    bus = dict(bus)
    if bus.get("interface") == "udp_relay":
        from drivers.canopen.udpbus import UdpRelayBus

        bus.pop("interface")
        bus.pop("bitrate", None)
        net = canopen.Network(UdpRelayBus(**bus))
        return net.connect()
    return canopen.Network().connect(**bus)


async def open_network(bus: dict, loop, executor, device: str):
    """Connect a ``canopen.Network`` to the python-can ``bus`` options off the
    event loop (canopen blocks); DeviceLost naming ``device`` if it cannot."""
    from drivers.errors import DeviceLost

    try:
        net = await loop.run_in_executor(executor, lambda: connect_network(**bus))
    except Exception as e:  # python-can raises CanError/OSError/ValueError by backend
        raise DeviceLost(device, f"cannot open CAN bus {bus}: {e}") from e
    return net
