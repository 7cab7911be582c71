"""The project's one root exception. Imports nothing, so every package (``tuner`` included,
which knows nothing of CAN) can derive its errors from it; callers catch one class.
"""


class HilTunerError(Exception):
    """Anything hil-tuner reports on purpose: bad input, an unreachable bus, a refused write,
    a damaged file. The command line prints it as one line; anything else is a bug."""
