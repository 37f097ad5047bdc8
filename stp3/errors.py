"""The one exception type for bad input (the CLI prints its message as one line and exits non-zero), and the
writable-folder check every command that writes shares."""

import os
from pathlib import Path


class UserError(Exception):
    """Bad input (missing data, bad argument, wrong checkpoint...). The message names the thing and what to do."""

    exit_code = 2


def check_writable(folder, what: str = "output folder") -> Path:
    """Create ``folder`` if needed and prove it is writable (a probe file); otherwise a one-line UserError."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write_probe_{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise UserError(f"cannot write to {what} {folder}: {e.strerror or e}; choose another --out") from None
    return folder
