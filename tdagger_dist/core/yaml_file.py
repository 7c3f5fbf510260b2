"""YAML a user wrote, read with errors that name the file (or ``--set`` value), the line and the problem."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml


def parse_yaml(text: str, *, where: str) -> Any:
    """``yaml.safe_load(text)``; a syntax error raises ``ValueError`` naming ``where`` and the line and column."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        hint = " (YAML indents with spaces, not tabs)" if "'\\t'" in str(err) else ""
        raise ValueError(f"{where} is not valid YAML{at}: {problem}{hint}") from None


def load_yaml(path: str | os.PathLike[str], *, what: str = "file") -> Any:
    """The YAML document of ``path``; a missing file, a directory, non-UTF-8 bytes or bad syntax raise ValueError."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{what} {str(p)!r} does not exist")
    if not p.is_file():
        raise ValueError(f"{what} {str(p)!r} is not a file")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{what} {str(p)!r} is not UTF-8 text (byte {err.start}): save it as UTF-8") from None
    return parse_yaml(text, where=f"{what} {str(p)!r}")
