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

    def seed(self, labels, stored: int) -> None:
        """Start from the store: its last labels and its attempt count."""
        self.recent.extend(int(v) for v in labels)
        self.total_attempts = int(stored)

    def add(self, label: int) -> None:
        self.picks += 1
        self.total_attempts += 1
        self.successes += int(label)
        self.recent.append(int(label))

    def rate(self, n: int) -> float | None:
        """Success share of the last ``n`` attempts (None before the first)."""
        if not self.recent:
            return None
        tail = list(self.recent)[-n:]
        return sum(tail) / len(tail)
