"""The exception types for bad input (the CLI prints their message as one line and exits non-zero): UserError and
its kinds ConfigError and CacheError; and the writable-folder check every command that writes shares."""

import os
from pathlib import Path


class UserError(Exception):
    """Bad input (missing data, bad argument, wrong checkpoint...). The message names the thing and what to do."""

    exit_code = 2
    worker_traceback = ""

    def __init__(self, *args):
        # torch re-raises a DataLoader worker's exception as type(e)("Caught <type> in DataLoader worker ...
        # Original Traceback ...\n<module>.<type>: <message>"): keep the worker's one-line message (the CLI prints
        # it as it is) and the traceback aside for --debug
        if (
            len(args) == 1
            and isinstance(args[0], str)
            and args[0].startswith("Caught ")
            and "\nOriginal Traceback" in args[0]
        ):
            self.worker_traceback = args[0]
            last = args[0].rstrip().splitlines()[-1]
            args = (last.split(": ", 1)[1] if ": " in last else last,)
        super().__init__(*args)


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


class CacheError(UserError):
    """A cache file that cannot be read: truncated, corrupt, or replaced while a run reads it."""


class ConfigError(UserError, ValueError):
    """A configuration problem (a preset, file, override or stored config); its message names the offending key
    or file. Also a ValueError, which it was before it became a UserError, so that callers catching bad values
    keep catching it."""
