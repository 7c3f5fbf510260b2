"""Result tables as CSV files, written whole: a temporary file renamed into place, so a reader never sees half."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any


def write_rows(path: Path, fields: list[str] | tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    """Write ``rows`` to the CSV ``path`` whole (a temporary file renamed into place); a missing field is empty."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, list(fields), extrasaction="ignore")
        w.writeheader()
        w.writerows({k: r.get(k, "") for k in fields} for r in rows)
    os.replace(tmp, path)
