"""Errors a user can cause (bad input, missing file, bus not reachable).

The CLI prints every :class:`~dbc.errors.HilTunerError` (this one included) as one line and
exits 2; anything else is a bug and keeps its traceback.
"""

from dbc.errors import HilTunerError


class UserError(HilTunerError):
    """A mistake the user can fix; the message says what and how."""
