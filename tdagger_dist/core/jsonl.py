"""Append-only JSON-lines files (the threshold log, the campaign's phases): durable appends, torn-tail-tolerant reads.

An append writes one line and, by default, fsyncs before returning, so an acknowledged entry survives a kill. A kill
mid-write can only leave a last line without its newline; :func:`read_jsonl` drops such a line when it does not
parse, and raises on any other invalid line (that is corruption, not a torn write).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def parse_object(line: str) -> dict[str, Any]:
    """One line as a JSON object; ``ValueError`` saying what is wrong otherwise."""
    try:
        entry = json.loads(line)
    except json.JSONDecodeError:
        raise ValueError("is not valid JSON") from None
    if not isinstance(entry, dict):
        raise ValueError(f"is a JSON {type(entry).__name__}, not an object")
    return entry


def read_jsonl(
    path: str | os.PathLike[str], parse: Callable[[str], dict[str, Any]] = parse_object
) -> list[dict[str, Any]]:
    """Entries of ``path`` in order (empty if absent); a torn last line is dropped, another bad one raises.

    ``parse`` turns a line into an entry and raises ``ValueError`` (its message completes "line N ...").
    """
    p = Path(path)
    if not p.exists():
        return []
    lines = p.read_text(encoding="utf-8").split("\n")
    entries = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            entries.append(parse(line))
        except ValueError as err:
            if i == len(lines) - 1:  # no newline after it: the write was cut by a kill
                continue
            raise ValueError(f"{p}: line {i + 1} {err}: {line[:80]!r}") from None
    return entries


def _builtin(value: Any) -> Any:
    """Numpy scalars (and anything with ``.item()``) as plain Python numbers."""
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def append_jsonl(path: str | os.PathLike[str], entry: dict[str, Any], *, fsync: bool = True) -> None:
    """Append ``entry`` as one line; with ``fsync`` it is on disk when this returns."""
    append_jsonl_many(path, [entry], fsync=fsync)


def append_jsonl_many(path: str | os.PathLike[str], entries: list[dict[str, Any]], *, fsync: bool = True) -> None:
    """Append ``entries`` in order, one line each, with one write and (``fsync``) one sync: a group commit.

    A kill mid-write leaves a prefix of them and at most one torn last line, which :func:`read_jsonl` drops.
    """
    if not entries:
        return
    with Path(path).open("a", encoding="utf-8") as f:
        f.write("".join(json.dumps(entry, default=_builtin) + "\n" for entry in entries))
        f.flush()
        if fsync:
            os.fsync(f.fileno())
