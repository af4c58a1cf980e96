"""What to tell people when the database cannot store data: a disk that is full, a database
file that is read-only or gone, a lock that does not come free. Each becomes a JSON 503 with
Retry-After for the browser and one log line that says what is wrong, never a plain-text 500
or a dropped connection."""

from __future__ import annotations

from dataclasses import dataclass


class StorageProblem(RuntimeError):
    def __init__(self, code: str, detail: str, log_line: str, retry_after: int = 30):
        super().__init__(log_line)
        self.code, self.detail, self.log_line, self.retry_after = code, detail, log_line, retry_after


@dataclass(frozen=True)
class _Kind:
    needles: tuple[str, ...]
    code: str
    detail: str
    log_line: str
    retry_after: int


KINDS = (
    _Kind(("database or disk is full", "no space left on device", "could not extend file", "disk full"),
          "storage_full", "the server cannot store data right now (its disk is full); nothing was changed",
          "the disk holding the database is full: free space, then requests succeed again", 60),
    _Kind(("readonly database", "read-only", "read only"),
          "storage_read_only", "the server cannot store data right now; nothing was changed",
          "the database is read-only (file or folder permissions, a read-only mount, or an immutable "
          "-wal/-shm file): make it writable", 60),
    _Kind(("unable to open database file", "disk i/o error", "database disk image is malformed"),
          "storage_error", "the server cannot reach its data right now; nothing was changed",
          "the database file cannot be opened or read (moved, deleted, corrupt, or a disk error)", 60),
    _Kind(("database is locked", "database table is locked", "lock timeout", "could not obtain lock"),
          "busy", "the server is busy; try again in a moment",
          "the database stayed locked past the busy timeout (another process holding the write lock)", 2),
)


LOST = _Kind((), "storage_reconnecting", "the server lost its database connection and is reconnecting; try again",
             "the database dropped the connection (a restart or a network break): the pool is replaced and "
             "the next requests reconnect", 1)


def storage_problem(e: BaseException) -> StorageProblem | None:
    """The storage problem behind a database error, or None if it is not one."""
    text = str(getattr(e, "orig", None) or e).lower()
    if getattr(e, "connection_invalidated", False):      # (SQLAlchemy saw a disconnect)
        return StorageProblem(LOST.code, LOST.detail, f"{LOST.log_line} ({text.splitlines()[0][:200]})",
                              LOST.retry_after)
    for k in KINDS:
        if any(n in text for n in k.needles):
            return StorageProblem(k.code, k.detail, f"{k.log_line} ({text.splitlines()[0][:200]})", k.retry_after)
    return None
