"""Start/stop of an emulator that ticks in its own thread on a CANopen network."""

from __future__ import annotations

import threading


class TickingEmulator:
    """Mixin: ``_start_ticking(name)`` runs ``self._run`` (which must return
    once ``self._stop`` is set) in a daemon thread; ``stop()`` joins it and
    disconnects ``self.network``; usable as a context manager."""

    network = None
    _thread: threading.Thread | None = None

    def _start_ticking(self, name: str) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self.network is not None:
            self.network.disconnect()
            self.network = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
