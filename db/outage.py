"""How a process reports a database it cannot reach, without flooding its log.

Background work that touches the database every second or so (the API's model and auth
refreshes, a trainer's progress writes) logged a warning at every attempt of an outage: two
lines a second from an idle API, 60-120 from a trainer, and nothing when the database came
back. An `OutageLog` logs the first failure, then at most every `every_s` while it lasts
(how long, how many attempts, the latest error), and one line when an attempt succeeds again.
"""

from __future__ import annotations

import logging
import threading
import time

REPEAT_EVERY_S = 30.0
"""While an outage lasts, one reminder this often."""


class OutageLog:
    def __init__(
        self, logger: logging.Logger, what: str, *, every_s: float = REPEAT_EVERY_S
    ) -> None:
        self.logger, self.what, self.every_s = logger, what, every_s
        self._lock = threading.Lock()
        self._since: float | None = None
        self._last_logged = 0.0
        self._attempts = 0

    @property
    def failing(self) -> bool:
        return self._since is not None

    def failed(self, error: str) -> None:
        """An attempt failed with `error` (its first line)."""
        now = time.monotonic()
        with self._lock:
            self._attempts += 1
            if self._since is None:
                self._since, self._last_logged, self._attempts = now, now, 1
                self.logger.warning("%s failed: %s", self.what, error)
            elif now - self._last_logged >= self.every_s:
                self._last_logged = now
                self.logger.warning(
                    "%s still failing after %.0f s (%d attempts): %s",
                    self.what, now - self._since, self._attempts, error,
                )  # fmt: skip

    def succeeded(self) -> None:
        """An attempt succeeded: ends an outage, saying so."""
        if self._since is None:  # the common case: no lock, no work
            return
        with self._lock:
            if self._since is None:
                return
            down_s, attempts = time.monotonic() - self._since, self._attempts
            self._since, self._attempts = None, 0
        self.logger.warning(
            "%s works again after %.0f s (%d failed attempts)", self.what, down_s, attempts
        )
