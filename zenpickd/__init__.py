"""zenpickd: the picking daemon and its array-code core (perception, learning)."""

__version__ = "0.1.0"
