"""Writing files so that nothing half-written ever sits under a final name."""

from __future__ import annotations

import hashlib
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_write(
    path: str | Path, keep_suffix: bool = False, tmp: str | Path | None = None
) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; when the block ends without an error the temporary is
    fsynced and renamed onto ``path`` (os.replace: readers see the old file or the new one, never a part). On
    an error it is removed and the error propagates, leaving ``path`` as it was.

    The temporary is ``<name>.tmp-<pid>`` in the same folder (a rename never crosses file systems);
    ``keep_suffix`` appends the final suffix again (``frame.png.tmp-<pid>.png``) for writers that pick the format
    from it (cv2.imwrite, cv2.VideoWriter, matplotlib). ``tmp`` names the temporary explicitly (the cache's
    scene files carry host and pid so that a cleanup can tell whose a stale one is). Usage::

        with atomic_write(out / "metrics.json") as tmp:
            tmp.write_text(text)
    """
    path = Path(path)
    if tmp is None:
        tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}" + (path.suffix if keep_suffix else ""))
    tmp = Path(tmp)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise
    try:
        _fsync(path.parent)  # the rename itself survives a crash
    except OSError:  # some file systems refuse fsync on a directory; the file itself is on disk
        pass


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's content, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class LockHeld(Exception):
    """:func:`hold_lock` found the lock taken; ``owner`` is what its holder wrote into the file (its pid)."""

    def __init__(self, path: Path, owner: str):
        super().__init__(f"{path} is held by pid {owner or 'unknown'}")
        self.path, self.owner = path, owner


def hold_lock(path: str | Path, exclusive: bool = True):
    """Take a ``flock`` on ``path`` without waiting and return the open file (the lock lasts while it stays open,
    and ends with the process however it ends, a SIGKILL included); LockHeld when another holder has it. An
    exclusive holder writes its pid into the file, for the message of the next one. The file is never removed:
    removing a lock file races with a process about to lock it."""
    import fcntl

    path = Path(path)
    fh = open(path, "a+")
    try:
        fcntl.flock(fh, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        owner = fh.read().strip()
        fh.close()
        raise LockHeld(path, owner) from None
    if exclusive:
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
    return fh


def lock_owners(paths) -> list[str]:
    """The pids written into those of ``paths`` (exclusive lock files) that are held now."""
    import fcntl

    owners = []
    for p in paths:
        with open(p, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                owners.append(fh.read().strip() or "unknown")
    return owners


def check_outside_inputs(out: str | Path, inputs: dict[str, str | Path | None], flag: str = "--out") -> None:
    """Refuse an output folder that is one of the ``inputs`` ({what: path}, None entries skipped) or lies inside
    one: a command never writes into what it reads (a cache, a dataroot). A UserError naming both."""
    from stp3.errors import UserError

    o = Path(out).resolve()
    for what, p in inputs.items():
        if p is None:
            continue
        q = Path(p).resolve()
        if o == q or q in o.parents:
            where = "is" if o == q else "lies inside"
            raise UserError(
                f"{flag} {out} {where} the {what} {p}, which this command only reads (inputs are never "
                f"written); choose an {flag} outside it"
            )
