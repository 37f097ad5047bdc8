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
