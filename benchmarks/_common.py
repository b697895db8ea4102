"""What the solver benchmarks share (run as scripts, they import it from their own folder)."""

from __future__ import annotations

import json
from typing import Any


def write_json(path: str, doc: dict[str, Any]) -> int:
    """Write a benchmark's JSON document to ``path``, say so; the exit code 0."""
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=1)
    print(f"wrote {path}")
    return 0
