"""When a failed queue item runs again: capped exponential backoff, then a terminal failure.

Pure (no database): `db.queue.fail` asks the policy for a `RetryDecision` and applies it.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta


@dataclass(frozen=True)
class RetryDecision:
    """Run again at `run_after`, or give up (`retry` False, `run_after` None)."""

    retry: bool
    run_after: datetime | None
    delay_s: float
    reason: str


@dataclass(frozen=True)
class RetryPolicy:
    """Retry with delays `base_delay_s * factor ** (attempt - 1)`, capped at `cap_s`.

    `attempts` counts the claims already made (they are counted at claim, so an item failing
    its first run has `attempts == 1`). An item stops after `max_attempts` runs; a row keeps
    its own `max_attempts` (copied from the policy when it is enqueued), and that value wins
    when `decide` is given it.
    """

    max_attempts: int = 3
    base_delay_s: float = 5.0
    factor: float = 2.0
    cap_s: float = 300.0

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if self.base_delay_s < 0 or self.cap_s < 0:
            raise ValueError("delays must not be negative")
        if self.factor < 1:
            raise ValueError("factor must be at least 1 (delays never shrink)")

    def delay_s(self, attempts: int) -> float:
        """Delay before the run that follows attempt number `attempts` (1-based)."""
        exponent = max(attempts - 1, 0)
        try:
            delay = self.base_delay_s * self.factor**exponent
        except OverflowError:
            return self.cap_s
        return min(delay, self.cap_s)

    def decide(
        self, attempts: int, now: datetime, *, max_attempts: int | None = None
    ) -> RetryDecision:
        limit = self.max_attempts if max_attempts is None else max_attempts
        if attempts >= limit:
            return RetryDecision(
                retry=False,
                run_after=None,
                delay_s=0.0,
                reason=f"gave up after {attempts} of {limit} attempts",
            )
        delay = self.delay_s(attempts)
        return RetryDecision(
            retry=True,
            run_after=now + timedelta(seconds=delay),
            delay_s=delay,
            reason=f"attempt {attempts} of {limit} failed; retry in {delay:g} s",
        )


def default_retry_policy() -> RetryPolicy:
    """3 runs, 5 s then 10 s apart (sim trials and training jobs both use it)."""
    return RetryPolicy()
