"""Files by content: a file's SHA-256 and JSON's view of a value (what keys and records compare)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, read a megabyte at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def plain_value(value: Any) -> Any:
    """JSON's view of a value (tuples become lists), so a stored key compares equal to a fresh one."""
    return json.loads(json.dumps(value))
