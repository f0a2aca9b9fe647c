"""Opaque keyset cursors for list endpoints (`?cursor=&limit=`).

A cursor is the sort key of the last row of a page, as URL-safe base64 of a small JSON
array, so a page is one indexed range query however deep the client goes, and rows added
meanwhile never shift what comes next. Clients pass `next_cursor` back unchanged.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

from service.errors import InvalidInput


def encode_cursor(*key: Any) -> str:
    raw = json.dumps(list(key), separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


def decode_cursor(cursor: str, types: tuple[type, ...]) -> tuple[Any, ...]:
    """The key in `cursor`, checked against `types`; `InvalidInput` names `cursor` if it is
    not one this service made."""
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        key = json.loads(base64.urlsafe_b64decode(padded.encode()))
    except (binascii.Error, ValueError, UnicodeDecodeError):
        key = None
    if not (
        isinstance(key, list)
        and len(key) == len(types)
        and all(
            isinstance(v, t) and not isinstance(v, bool) for v, t in zip(key, types, strict=True)
        )
    ):
        raise InvalidInput(
            "cursor is not one this service returned: pass next_cursor back unchanged",
            field="cursor",
        )
    return tuple(key)
