"""Retry decisions: capped exponential backoff, then give up."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from db.retry import RetryPolicy, default_retry_policy

NOW = datetime(2031, 1, 1, tzinfo=UTC)


def test_backoff_grows_then_caps() -> None:
    policy = RetryPolicy(max_attempts=10, base_delay_s=2.0, factor=3.0, cap_s=100.0)
    delays = [policy.decide(n, NOW).delay_s for n in range(1, 7)]
    assert delays == [2.0, 6.0, 18.0, 54.0, 100.0, 100.0]
    decision = policy.decide(2, NOW)
    assert decision.retry and decision.run_after == NOW + timedelta(seconds=6)


def test_gives_up_at_max_attempts() -> None:
    policy = RetryPolicy(max_attempts=3)
    assert policy.decide(2, NOW).retry
    final = policy.decide(3, NOW)
    assert not final.retry and final.run_after is None
    assert "gave up after 3 of 3" in final.reason


def test_the_rows_own_limit_wins() -> None:
    policy = RetryPolicy(max_attempts=3)
    assert policy.decide(3, NOW, max_attempts=5).retry
    assert not policy.decide(1, NOW, max_attempts=1).retry


def test_huge_attempt_counts_do_not_overflow() -> None:
    policy = RetryPolicy(max_attempts=10_000, base_delay_s=1.0, factor=10.0, cap_s=60.0)
    assert policy.decide(5_000, NOW).delay_s == 60.0


def test_invalid_policies_are_refused() -> None:
    with pytest.raises(ValueError):
        RetryPolicy(max_attempts=0)
    with pytest.raises(ValueError):
        RetryPolicy(factor=0.5)
    with pytest.raises(ValueError):
        RetryPolicy(base_delay_s=-1)


def test_default_policy() -> None:
    policy = default_retry_policy()
    assert policy.max_attempts == 3
    assert [policy.decide(n, NOW).delay_s for n in (1, 2)] == [5.0, 10.0]
    with pytest.raises(AttributeError):
        policy.max_attempts = 4  # type: ignore[misc]
