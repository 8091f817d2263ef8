"""sd_notify datagrams arrive on a test socket; without NOTIFY_SOCKET all is a no-op."""

import socket

from zenpickd.notify import Notifier, watchdog_interval


def test_datagrams_reach_the_socket(tmp_path):
    path = tmp_path / "notify.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(path))
    rx.settimeout(2)
    try:
        n = Notifier(str(path))
        assert n.ready("idle") and n.watchdog() and n.stopping()
        got = [rx.recv(4096).decode() for _ in range(3)]
    finally:
        rx.close()
    assert got == ["READY=1\nSTATUS=idle", "WATCHDOG=1", "STOPPING=1"]


def test_no_socket_is_a_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert Notifier().ready() is False


def test_watchdog_interval_is_half_the_period(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", "1")  # meant for another process
    assert watchdog_interval() is None


def test_a_reader_that_never_reads_does_not_block_the_sender(tmp_path):
    path = tmp_path / "full.sock"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(path))
    try:
        n = Notifier(str(path))
        sent = [n.watchdog() for _ in range(5000)]  # far more than the buffer holds
    finally:
        rx.close()
    assert sent[0] is True and sent[-1] is False
