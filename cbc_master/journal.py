"""Append-only journal of finished evaluations and points (JSON lines, fsynced per line).

Why a journal rather than FMU state files: every evaluation is a deterministic function of its
request, so a resumed run replays the same algorithm and takes finished evaluations from the
journal instead of recomputing them. A kill -9 loses at most the line being written, which is
skipped on reading.
"""
from __future__ import annotations

import json
import os
from pathlib import Path


class Journal:
    def __init__(self, path: str | Path, resume: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.evals: dict[str, dict] = {}
        self.entries: list[dict] = []
        if resume and self.path.exists():
            self._load()
        elif self.path.exists():
            self.path.unlink()
        self._fh = open(self.path, "a", encoding="utf-8")

    def _load(self) -> None:
        good = 0
        with open(self.path, encoding="utf-8") as f:
            for line in f:
                try:
                    e = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line cut by a kill: everything after it is untrusted
                good += len(line.encode("utf-8"))
                self._index(e)
        with open(self.path, "r+b") as f:  # drop a partial last line so appends stay parseable
            f.truncate(good)

    def append(self, entry: dict) -> None:
        self._fh.write(json.dumps(entry, allow_nan=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._index(entry)

    def _index(self, entry: dict) -> None:
        self.entries.append(entry)
        if entry.get("kind") == "eval":
            self.evals[entry["key"]] = entry["result"]

    def find(self, kind: str, **match) -> dict | None:
        for e in self.entries:
            if e.get("kind") == kind and all(e.get(k) == v for k, v in match.items()):
                return e
        return None

    def close(self) -> None:
        self._fh.close()
