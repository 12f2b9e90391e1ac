"""The root of the project's exception family.

Each package derives its own error from :class:`MapperError` (``RigError``, ``LogError``,
``FusionError``, ``MapError`` ...). The ``mapper`` command prints any of them as one line on
stderr, so their messages must say what was wrong, where, and what to do.
"""


class MapperError(Exception):
    """A user-facing error: bad input, a bad file or a bad setting."""
