"""Wire-level emulators of the cell's devices, backed by a world.

Each emulator speaks a real protocol (CANopen CiA 402/401 on python-can,
GRBL G-code on a pty, Modbus TCP) and moves a world that satisfies the
small protocols in ``drivers.emulators.backends``: the pybullet world
(``drivers.sim.world.World``) or the kinematic stand-in
(``drivers.emulators.standin.KinematicCell``). The CiA 402 drives can also
run in processes of their own (``cia402_process``), the world following
their positions through shared memory.
"""
