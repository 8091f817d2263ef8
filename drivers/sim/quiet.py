"""Keep C code's printf() out of the daemon's output (one log format in the journal).

pybullet prints a build banner (stderr) when it is imported and ``argv[0]=``
(stdout) when it connects, through C's stdio, past Python's logging:
``stdout_silenced()`` points file descriptors 1 and 2 at /dev/null for a
block and flushes C's buffers before it points them back.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys


def _c_flush() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def stdout_silenced():
    sys.stdout.flush()
    sys.stderr.flush()
    _c_flush()
    saved = (os.dup(1), os.dup(2))
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        _c_flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
