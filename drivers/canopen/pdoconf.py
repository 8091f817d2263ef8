"""Writing and checking one PDO's communication and mapping parameters by SDO.

Shared by the gantry and gripper drivers. ``write(index, value, sub)`` and
``read(index, sub)`` are the driver's own SDO accessors (async, typed
errors). The order is CiA 301's procedure for the mapping objects: PDO not
valid (COB-ID bit 31), mapping count 0, the entries, the count, the
transmission type (and further communication entries), PDO valid.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Sequence

from drivers.errors import DeviceRefused

Write = Callable[[int, int, int], Awaitable[None]]
Read = Callable[[int, int], Awaitable[int]]
INVALID = 0x80000000
EVENT_DRIVEN = (254, 255)


async def configure(write: Write, comm: int, mapping: int, cob: int,
                    entries: Sequence[int], extra: dict[int, int] | None = None) -> None:
    """Map ``entries`` into the PDO at ``comm``/``mapping`` with COB-ID ``cob``,
    transmission type 255 and ``extra`` {communication sub: value}."""
    await write(comm, INVALID | cob, 1)
    await write(mapping, 0, 0)
    for k, e in enumerate(entries, 1):
        await write(mapping, e, k)
    await write(mapping, len(entries), 0)
    await write(comm, 255, 2)
    for sub, value in (extra or {}).items():
        await write(comm, value, sub)
    await write(comm, cob, 1)


async def verify(read: Read, device: str, name: str, comm: int, mapping: int, cob: int,
                 entries: Sequence[int]) -> None:
    """Refuse (DeviceRefused naming ``device``, the object and the value) a PDO
    that is not valid on ``cob``, not event-driven, or mapped otherwise."""
    got = await read(comm, 1)
    if got != cob:
        why = "not valid (bit 31)" if got & INVALID else f"needs 0x{cob:03X}"
        raise DeviceRefused(device, f"0x{comm:04X}:1 {name} COB-ID = 0x{got:08X}: {why}")
    tt = await read(comm, 2)
    if tt not in EVENT_DRIVEN:
        raise DeviceRefused(device, f"0x{comm:04X}:2 {name} transmission type = {tt}: needs "
                                    "254 or 255 (event-driven)")
    n = await read(mapping, 0)
    got_map = [await read(mapping, k) for k in range(1, n + 1)]
    if got_map != list(entries):
        raise DeviceRefused(device, f"0x{mapping:04X} {name} mapping = "
                                    f"{[f'0x{v:08X}' for v in got_map]}: needs "
                                    f"{[f'0x{v:08X}' for v in entries]}")
