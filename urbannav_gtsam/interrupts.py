"""Ctrl-C and SIGTERM taken between messages, never in the middle of one.

A ``KeyboardInterrupt`` raised inside ``Navigator.push`` can land half-way through adding an
epoch to the factor graph (the epoch registered, its factors not yet in iSAM2), and the
interrupted run's final solve then fails on the half-added epoch. While a replay feeds its
messages, :class:`BetweenMessages` notes the signal instead and re-raises it through the
handler that was installed (Python's default raises ``KeyboardInterrupt``) at the next
:meth:`BetweenMessages.check`, which the feeder calls after each message.
"""

from __future__ import annotations

import signal
from types import FrameType
from typing import Any

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class BetweenMessages:
    """Context manager deferring SIGINT and SIGTERM to :meth:`check` (main thread only; signals
    whose handler is not a Python function, e.g. ignored, are left alone)."""

    def __init__(self) -> None:
        self._old: dict[int, Any] = {}
        self._pending: int | None = None

    def _note(self, signum: int, frame: FrameType | None) -> None:
        self._pending = self._pending or signum

    def __enter__(self) -> BetweenMessages:
        for sig in _SIGNALS:
            try:
                old = signal.getsignal(sig)
                if callable(old):
                    signal.signal(sig, self._note)
                    self._old[sig] = old
            except ValueError:  # not the main thread: leave signals alone
                break
        return self

    def check(self) -> None:
        """Hand a signal noted since the last check to its own handler (which may raise)."""
        if self._pending is None:
            return
        signum, self._pending = self._pending, None
        self._restore()
        handler = self._old.pop(signum, None)
        self._old.clear()
        if callable(handler):
            handler(signum, None)

    def _restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def __exit__(self, *exc: object) -> None:
        self._restore()
        self._old.clear()
        self.check()
