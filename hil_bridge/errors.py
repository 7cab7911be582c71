"""Errors a user can cause (bad input, missing file, bus not reachable).

The CLI prints these as one line and exits 2; anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """A mistake the user can fix; the message says what and how."""
