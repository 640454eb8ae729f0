"""Small shared helpers: self-describing JSON files and a fixed-rate pacer."""
from __future__ import annotations

import json
import time
from pathlib import Path

__all__ = ["write_json", "read_json", "Pacer"]


def write_json(path, fmt: str, body: dict) -> Path:
    """Write ``{"format": fmt, "version": 1, **body}`` as indented JSON."""
    path = Path(path)
    path.write_text(json.dumps({"format": fmt, "version": 1, **body}, indent=1))
    return path


def read_json(path, fmt: str, what: str, build):
    """Read a file written by :func:`write_json` and ``build(doc)`` from it; a wrong
    format or missing field raises ValueError naming ``what`` the file should be."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict) or doc.get("format") != fmt:
            raise KeyError("format")
        return build(doc)
    except (KeyError, TypeError, IndexError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a foamlab {what} file ({err})") from None


class Pacer:
    """Keeps a loop at ``rate_hz``: ``wait()`` sleeps until the next tick; a late
    loop restarts the schedule instead of bursting to catch up. Returns whether
    the tick was on time."""

    def __init__(self, rate_hz):
        self.period = 0.0 if rate_hz is None else 1.0 / float(rate_hz)
        self.next = time.monotonic()

    def wait(self) -> bool:
        self.next += self.period
        delay = self.next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
            return True
        self.next = time.monotonic()
        return False
