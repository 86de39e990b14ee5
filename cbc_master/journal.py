"""Append-only journal of finished evaluations and points (JSON lines, fsynced per line).

Why a journal rather than FMU state files: every evaluation is a deterministic function of its
request, so a resumed run replays the same algorithm and takes finished evaluations from the
journal instead of recomputing them. The journal is the source of truth of a run, so it is never
destroyed implicitly: a new run into a folder that holds one refuses (``--resume`` or
``--overwrite``), one run at a time holds the folder's lock, and a damaged line costs only that line
(reported by number, its evaluation recomputed).

Why a checksum per line: a line can be damaged and still be valid JSON (a byte flipped inside a key,
a digit changed inside a result); trusted, it would crash the resume or give another branch. Each
line carries the format version ``v``, the fingerprint of the run that wrote it (``run``, when the
journal has one) and ``sha256``, the hash of the line's canonical JSON without it; a line whose hash
does not match is reported and dropped, never trusted and never fatal. Lines of format 1 (written
before checksums: neither ``v`` nor ``sha256``) are accepted as legacy, unverified, with a note, only
in a journal that was begun in format 1 (its meta line is of format 1) and only before its first
checksummed line (a format-1 journal continued by this master has its old lines first): a changed
digit in them cannot be detected, a changed key name still is. Anywhere else a line without a
checksum is damage (a checksum stripped is no licence to skip the check): reported, dropped,
recomputed.

Why the file is opened for appending only at the first append: a run that needs to append nothing
(a resume of a finished run) only reads, so it succeeds where the journal is read-only (a file made
read-only, a folder on a read-only mount) and changes nothing. The folder's lock is taken as before;
when the lock file cannot be created because the folder is not writable, a run may still read, and
its first append stops with `JournalNotWritable` (an ``OSError``: reported as NotWritable).
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import threading
from pathlib import Path
from typing import Literal

Mode = Literal["new", "resume", "overwrite"]

#: the format of the lines this master writes (1: before checksums, read as legacy)
FORMAT = 2
#: what a line carries beside its entry (an entry may not use these keys)
RESERVED = ("v", "run", "sha256")


class JournalError(RuntimeError):
    """The output folder cannot be used as asked (in use, holds an earlier run, ...)."""


class JournalNotWritable(OSError):
    """The journal must be appended to (or emptied) and cannot be: the file or its folder is read-only
    (``errno``, ``strerror`` and ``filename`` as the OSError that said so). Raised at the first write,
    never when a run only reads."""


#: the errors that say a file or folder cannot be written (as opposed to a full disk, ...)
_READ_ONLY = (errno.EACCES, errno.EROFS, errno.EPERM)


def canonical(obj: object) -> bytes:
    """The JSON text a checksum is taken of: sorted keys, no spaces, ASCII (one text per value)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True).encode()


def checksum(body: dict) -> str:
    """sha256 of a line's canonical JSON without its checksum."""
    return hashlib.sha256(canonical(body)).hexdigest()


class _Twice(ValueError):
    """A key twice in one JSON object: what a byte flipped into another key's name gives."""


def _once(pairs: list[tuple[str, object]]) -> dict:
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set = set()
        raise _Twice(next(k for k, _ in pairs if k in seen or seen.add(k)))
    return d


def _problem(entry: object) -> str | None:
    """Why a parsed line is not a journal entry (None if it is one)."""
    if not isinstance(entry, dict) or not isinstance(entry.get("kind"), str):
        return "not an object with a 'kind'"
    if entry["kind"] == "eval":
        if not isinstance(entry.get("key"), str) or not isinstance(entry.get("result"), dict):
            return "an 'eval' entry without a string 'key' and an object 'result'"
    return None


def _unknown_names(entry: dict) -> str | None:
    """For an unverified (format 1) line: field names its consumers do not know (a byte flipped in a
    key), which would make the resume crash instead of recomputing."""
    from dataclasses import fields

    if entry["kind"] == "eval":
        from .evaluation import EvalResult

        bad = set(entry["result"]) - {f.name for f in fields(EvalResult)}
        return f"an 'eval' result with unknown fields {sorted(bad)}" if bad else None
    if entry["kind"] == "sweep":
        from .records import PointRecord

        known = {f.name for f in fields(PointRecord)}
        points, lost = entry.get("points"), entry.get("lost")
        if not isinstance(points, list) or not all(isinstance(p, dict) for p in points):
            return "a 'sweep' entry without a list of points"
        bad = set().union(*(set(p) - known for p in points))
        if bad:
            return f"a 'sweep' point with unknown fields {sorted(bad)}"
        if not isinstance(lost, list) or not all(isinstance(x, list) and len(x) == 2 for x in lost):
            return "a 'sweep' entry without a list of [alive, gone] brackets"
        if not isinstance(entry.get("cost", {}), dict):
            return "a 'sweep' entry whose cost is not an object"
    return None


def _verify(entry: object) -> tuple[dict | None, object, str | None, bool]:
    """(entry without its line fields, its run fingerprint, why it is not trusted, legacy?)"""
    if not isinstance(entry, dict):
        return None, None, "not an object with a 'kind'", False
    if "v" not in entry and "sha256" not in entry:  # format 1: before checksums
        why = _problem(entry) or _unknown_names(entry)
        return (None if why else entry), None, why, True
    digest = entry.pop("sha256", None)
    if not isinstance(digest, str):
        return None, None, "no checksum (sha256) beside its format version", False
    if checksum(entry) != digest:
        return None, None, "checksum does not match (the line was changed after it was written)", False
    version = entry.pop("v", None)
    if version != FORMAT:
        return None, None, f"format version {version!r}; this master reads {FORMAT} (and 1, unverified)", False
    stamp = entry.pop("run", None)
    why = _problem(entry)
    return (None if why else entry), stamp, why, False


class Journal:
    """The journal of one output folder, opened for a new run, a resume or an overwrite.

    `stamp`: what identifies the run (rig, FMU, corrector fingerprints); every line appended carries
    it, so that a journal whose meta line is lost can still be checked (see ``run.run_trace``)."""

    def __init__(self, path: str | Path, mode: Mode = "new", stamp: dict | None = None):
        if mode not in ("new", "resume", "overwrite"):
            raise ValueError(f"mode={mode!r}: expected 'new', 'resume' or 'overwrite'")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stamp = stamp
        self.evals: dict[str, dict] = {}
        self.entries: list[dict] = []
        self.stamps: list[object] = []  # the run fingerprint each entry carries (None: none), as entries
        self.lines: list[int] = []      # the line number of each entry (0: appended by this process)
        self.problems: list[str] = []  # damaged lines found on loading, by number
        self.notes: list[str] = []     # what the loading did that is not damage (legacy lines, a restart)
        self._append_lock = threading.Lock()
        self._fh = None        # opened for appending at the first append (a run that only reads never opens it)
        self._closed = False
        self.appended = 0      # entries this process appended
        self._lock, self._lock_error = self._take_lock()
        try:
            exists = self.path.exists() and self.path.stat().st_size > 0 and bool(self.path.read_bytes().strip())
            #: the file held something when opened (a journal of an earlier run, intact or not); an empty
            #: file (or one of blank lines) holds nothing: it is not one
            self.existed = exists
            if mode == "new" and exists:
                if not self._meta_only():
                    raise JournalError(f"{self.path.parent} holds the journal of an earlier run ({self.path.name}): "
                                       "pass --resume to continue it, or --overwrite to discard it")
                self._writable()
                self.path.write_bytes(b"")  # only the meta line of a run that finished nothing: nothing to keep
                self._writer()              # (emptied by this process: removed by abandon, as one it made)
                self.notes.append(f"{self.path.name} held only the meta line of a run that finished no work; "
                                  "started anew")
            elif mode == "resume" and exists:
                self._load()
            elif mode == "overwrite":  # discarding is a write: the file is emptied now, not at the first append
                self._writable()
                self.path.unlink(missing_ok=True)
                self._writer()
        except BaseException:  # refused, or a write it needs failed: the folder is free again
            if self._fh is not None:
                self._fh.close()
            self._release()
            raise
        self._fresh = not self.entries and not self.problems  # nothing in it that this process did not write

    def _take_lock(self) -> tuple[object, OSError | None]:
        """(the folder's lock file, held; None) or, when the lock file cannot be created because the
        folder is not writable, (None, why): then this process may read but never write."""
        where = self.path.parent / ".lock"
        try:
            fh = open(where, "a+")
        except OSError as e:
            if e.errno not in _READ_ONLY:
                raise
            try:  # an existing lock file that is read-only (or on a read-only mount) is locked all the same
                fh = open(where, "r")
            except OSError:
                return None, e
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise JournalError(f"{self.path.parent} is in use by another run (its lock is held); "
                               "wait for it, or use another --out folder") from None
        return fh, None

    def _writable(self) -> None:
        """Refuse to change the journal without the folder's lock (one run at a time)."""
        if self._lock is None:
            e = self._lock_error
            raise JournalNotWritable(e.errno, f"{e.strerror} (the folder's lock cannot be taken, so {self.path.name} "
                                     "cannot be appended to)", e.filename)

    def _writer(self):
        """The journal opened for appending: at the first append (a read-only journal is refused here)."""
        if self._fh is None:
            if self._closed:
                raise ValueError(f"{self.path} is closed")
            self._writable()
            try:
                self._fh = open(self.path, "a", encoding="utf-8")
            except OSError as e:
                if e.errno not in _READ_ONLY:
                    raise
                raise JournalNotWritable(e.errno, e.strerror, e.filename or str(self.path)) from None
        return self._fh

    def _parse(self, data: bytes):
        """(line number, entry, run fingerprint, why not trusted, legacy?, its form) of each non-blank
        line; the form: 1 (an object without ``v`` and ``sha256``) or 2 (with either), and whether it
        reads as a meta line ("meta1", "meta2"), or None (not JSON, not an object)."""
        for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line, object_pairs_hook=_once)
            except json.JSONDecodeError as e:
                yield number, None, None, f"not JSON ({e.msg})", False, None
                continue
            except _Twice as e:
                yield number, None, None, f"the key {e.args[0]!r} twice in one object (a damaged key)", False, None
                continue
            form = None
            if isinstance(entry, dict):
                form = ("meta" if entry.get("kind") == "meta" else "") + ("2" if "v" in entry or "sha256" in entry
                                                                          else "1")
            yield (number, *_verify(entry), form)

    def _meta_only(self) -> bool:
        """The file holds nothing but intact meta lines (and a line cut by a kill): no work to lose."""
        data = self.path.read_bytes()
        data = data[: data.rfind(b"\n") + 1]
        parsed = list(self._parse(data))
        return all(e is not None and e["kind"] == "meta" for _, e, _, _, _, _ in parsed)

    def _load(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):  # a line cut by a kill: drop it so appends stay parseable
            cut = data.rfind(b"\n") + 1      # (its entry is recomputed and appended: a write in any case)
            self._writable()
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        legacy = []
        parsed = list(self._parse(data))
        # format 1 is legacy only in a journal begun in it (its meta line of format 1, or none at all) and
        # only before its first checksummed line; elsewhere a line without a checksum had it stripped
        forms = [f for *_, f in parsed if f is not None]
        meta = next((f for f in forms if f.startswith("meta")), None)
        first_v2 = next((n for n, *_, f in parsed if f is not None and f.endswith("2")), None)
        for number, entry, stamp, why, old, _ in parsed:
            if old and not why and (meta == "meta2" or (first_v2 is not None and number > first_v2)):
                where = (f"its meta line is of format {FORMAT}" if meta == "meta2" else
                         f"line {first_v2} before it is of format {FORMAT}")
                why = (f"no checksum (no 'v' and 'sha256') in a journal with checksums ({where}): "
                       "the line was changed after it was written")
            if why:
                self.problems.append(f"{self.path.name} line {number}: {why}; skipped, recomputed")
                continue
            if old:
                legacy.append(number)
            self._index(entry, stamp, number)
        if legacy:
            span = f"line {legacy[0]}" if len(legacy) == 1 else f"{len(legacy)} lines ({legacy[0]}-{legacy[-1]})"
            self.notes.append(f"{self.path.name}: {span} of format 1 (written before checksums) taken unverified: "
                              "a changed digit in them cannot be detected (--overwrite recomputes them)")

    @property
    def holds_work(self) -> bool:
        """Anything beyond meta lines: an entry of work, or a damaged line (which may have been one)."""
        return bool(self.problems) or any(e["kind"] != "meta" for e in self.entries)

    def append(self, entry: dict) -> None:
        """Append one entry, durably, with its format version, run fingerprint and checksum; safe from
        several threads (the sweep runs beside the trace)."""
        taken = [k for k in RESERVED if k in entry]
        if taken:
            raise ValueError(f"a journal entry may not use the keys {taken} (the line's own)")
        body = {"v": FORMAT, **entry, **({} if self.stamp is None else {"run": self.stamp})}
        # the checksum of what a reader will parse (keys become strings, tuples lists)
        digest = checksum(json.loads(json.dumps(body, allow_nan=True)))
        line = json.dumps({**body, "sha256": digest}, allow_nan=True) + "\n"
        with self._append_lock:
            fh = self._writer()
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
            self.appended += 1
            self._index(entry, self.stamp, 0)

    def _index(self, entry: dict, stamp: object, number: int) -> None:
        self.entries.append(entry)
        self.stamps.append(stamp)
        self.lines.append(number)
        if entry.get("kind") == "eval":
            self.evals[entry["key"]] = entry["result"]

    def drop_foreign(self) -> None:
        """Drop the entries of work stamped by another run than this journal's (lines joined from
        another folder's journal): reported by line, recomputed."""
        if self.stamp is None:
            return
        keep = [i for i, (e, s) in enumerate(zip(self.entries, self.stamps))
                if e["kind"] == "meta" or s is None or s == self.stamp]
        if len(keep) == len(self.entries):
            return
        for i in sorted(set(range(len(self.entries))) - set(keep)):
            self.problems.append(f"{self.path.name} line {self.lines[i]}: made by another run (its fingerprint "
                                 f"{self.stamps[i]!r}, this run's {self.stamp!r}); skipped, recomputed")
        self.entries, self.stamps, self.lines = ([x[i] for i in keep] for x in (self.entries, self.stamps, self.lines))
        self.evals = {e["key"]: e["result"] for e in self.entries if e["kind"] == "eval"}

    def stamps_of_work(self) -> tuple[int, list]:
        """(entries of work without a run fingerprint, the distinct fingerprints other than this
        journal's that entries of work carry): what a lost meta line can be checked by."""
        work = [s for e, s in zip(self.entries, self.stamps) if e["kind"] != "meta"]
        others: list = []
        for s in work:
            if s is not None and s != self.stamp and s not in others:
                others.append(s)
        return sum(s is None for s in work), others

    def restart(self) -> None:
        """Empty a journal that holds no work (only the meta line of a run with other settings)."""
        if self.holds_work:
            raise JournalError(f"{self.path} holds work: it is not emptied implicitly (--overwrite discards it)")
        with self._append_lock:
            self._writer().truncate(0)
            self.entries, self.stamps, self.lines, self.evals = [], [], [], {}
            self._fresh = True

    def find(self, kind: str, **match) -> dict | None:
        for e in self.entries:
            if e.get("kind") == kind and all(e.get(k) == v for k, v in match.items()):
                return e
        return None

    def _release(self) -> None:
        if self._lock is not None and not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def abandon(self) -> None:
        """Close after a run was refused before any work: a journal this process made that holds only
        its meta line is removed, so it cannot block the corrected rerun. Any other is kept."""
        if self._closed:
            return
        mine = self._fh is not None and self._fresh and all(e["kind"] == "meta" for e in self.entries)
        if mine:
            self.path.unlink(missing_ok=True)
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._fh is not None:
                self._fh.close()
        finally:
            self._release()
