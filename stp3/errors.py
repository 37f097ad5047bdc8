"""The one exception type for bad input: the CLI prints its message as one line and exits non-zero."""


class UserError(Exception):
    """Bad input (missing data, bad argument, wrong checkpoint...). The message names the thing and what to do."""

    exit_code = 2
