"""Append-only journal of finished evaluations and points (JSON lines, fsynced per line).

Why a journal rather than FMU state files: every evaluation is a deterministic function of its
request, so a resumed run replays the same algorithm and takes finished evaluations from the
journal instead of recomputing them. The journal is the source of truth of a run, so it is never
destroyed implicitly: a new run into a folder that holds one refuses (``--resume`` or
``--overwrite``), one run at a time holds the folder's lock, and a damaged line costs only that line
(reported by number, its evaluation recomputed).
"""
from __future__ import annotations

import fcntl
import json
import os
import threading
from pathlib import Path
from typing import Literal

Mode = Literal["new", "resume", "overwrite"]


class JournalError(RuntimeError):
    """The output folder cannot be used as asked (in use, holds an earlier run, ...)."""


def _problem(entry: object) -> str | None:
    """Why a parsed line is not a journal entry (None if it is one)."""
    if not isinstance(entry, dict) or not isinstance(entry.get("kind"), str):
        return "not an object with a 'kind'"
    if entry["kind"] == "eval":
        if not isinstance(entry.get("key"), str) or not isinstance(entry.get("result"), dict):
            return "an 'eval' entry without a string 'key' and an object 'result'"
    return None


class Journal:
    """The journal of one output folder, opened for a new run, a resume or an overwrite."""

    def __init__(self, path: str | Path, mode: Mode = "new"):
        if mode not in ("new", "resume", "overwrite"):
            raise ValueError(f"mode={mode!r}: expected 'new', 'resume' or 'overwrite'")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.evals: dict[str, dict] = {}
        self.entries: list[dict] = []
        self.problems: list[str] = []  # damaged lines found on loading, by number
        self._append_lock = threading.Lock()
        self._lock = open(self.path.parent / ".lock", "a+")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise JournalError(f"{self.path.parent} is in use by another run (its lock is held); "
                               "wait for it, or use another --out folder") from None
        exists = self.path.exists() and self.path.stat().st_size > 0
        if mode == "new" and exists:
            self._release()
            raise JournalError(f"{self.path.parent} holds the journal of an earlier run ({self.path.name}): "
                               "pass --resume to continue it, or --overwrite to discard it")
        if mode == "resume" and exists:
            self._load()
        elif mode == "overwrite" and self.path.exists():
            self.path.unlink()
        self._fh = open(self.path, "a", encoding="utf-8")

    def _load(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):  # a line cut by a kill: drop it so appends stay parseable
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except json.JSONDecodeError as e:
                self.problems.append(f"{self.path.name} line {number}: not JSON ({e.msg}); skipped, recomputed")
                continue
            why = _problem(entry)
            if why:
                self.problems.append(f"{self.path.name} line {number}: {why}; skipped, recomputed")
                continue
            self._index(entry)

    def append(self, entry: dict) -> None:
        """Append one entry, durably; safe from several threads (the sweep runs beside the trace)."""
        line = json.dumps(entry, allow_nan=True) + "\n"
        with self._append_lock:
            self._fh.write(line)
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

    def _release(self) -> None:
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()
            self._release()
