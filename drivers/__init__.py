"""Hardware drivers: cameras, gantries, grippers, PLCs and the simulated world.

Drivers know their wire protocol and their device, nothing about picking:
nothing under ``drivers`` imports ``zenpickd``.
"""
