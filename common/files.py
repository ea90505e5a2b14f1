"""The one way to write a file: atomically (a temporary file beside it, then a rename)."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_output(path: Path, private: bool = False) -> Iterator[IO[bytes]]:
    """A binary file to write ``path`` through: it appears whole on success, and not at all (nor any
    temporary file) if the block raises. ``private``: readable and writable by its owner only (mode 600,
    from its creation on)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o666), "wb") as f:
            yield f
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_atomic(path: Path, data: str | bytes, private: bool = False) -> Path:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one, never a part
    (``private``: mode 600)."""
    with atomic_output(path, private) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def write_json_atomic(path: Path, obj: Any) -> Path:
    """``obj`` as indented JSON, atomically."""
    return write_atomic(path, json.dumps(obj, indent=2) + "\n")
