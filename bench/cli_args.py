"""Argument parsing shared by the benchmark scripts: a bad argument is one line and exit 2
(design.md section 11), numbers are checked where they are parsed."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any, NoReturn


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def at_least(kind: type, low: float, *, exclusive: bool = False) -> Callable[[str], Any]:
    """An argparse `type`: a number of `kind` that is >= `low` (> with `exclusive`)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (value > low if exclusive else value >= low):
            sign = ">" if exclusive else ">="
            raise argparse.ArgumentTypeError(f"must be {sign} {low}, got {text}")
        return value

    return parse


def positive(kind: type) -> Callable[[str], Any]:
    return at_least(kind, 0, exclusive=True)


def database_url(text: str) -> str:
    """An argparse `type` for `--database-url`: SQLite or Postgres, as `db.engine` takes."""
    from db.engine import DatabaseURLError, normalize_url

    try:
        normalize_url(text)
    except DatabaseURLError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text
