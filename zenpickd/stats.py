"""Pick counters for status and progress: this run's picks, successes and
the recent labels (also those of earlier runs, from the store)."""

from __future__ import annotations

import collections


class PickStats:
    def __init__(self, recent: int = 100) -> None:
        self.picks = 0            # attempts this run
        self.successes = 0
        self.total_attempts = 0   # in the store
        self.recent: collections.deque[int] = collections.deque(maxlen=recent)
        self.bad_frames = 0           # refused by the frame check, this run
        self.bad_frames_in_a_row = 0
        self.last_bad_frame = ""

    def seed(self, labels, stored: int) -> None:
        """Start from the store: its last labels and its attempt count."""
        self.recent.extend(int(v) for v in labels)
        self.total_attempts = int(stored)

    def add(self, label: int) -> None:
        self.picks += 1
        self.total_attempts += 1
        self.successes += int(label)
        self.recent.append(int(label))

    def frame(self, bad: bool, reason: str = "") -> int:
        """Count a checked frame; returns the bad frames in a row."""
        if bad:
            self.bad_frames += 1
            self.bad_frames_in_a_row += 1
            self.last_bad_frame = reason
        else:
            self.bad_frames_in_a_row = 0
        return self.bad_frames_in_a_row

    def rate(self, n: int) -> float | None:
        """Success share of the last ``n`` attempts (None before the first)."""
        if not self.recent:
            return None
        tail = list(self.recent)[-n:]
        return sum(tail) / len(tail)
