"""One error hierarchy for the whole project, rooted in ``ValueError``.

The core raises these with the numbers in the message; the command-line edges translate them into
one line on standard error and exit status 2 (see ``catalog.cliutil``).
"""

from __future__ import annotations


class PaintlightError(ValueError):
    """Base of every error paintlight raises on bad input or usage.

    Parameters
    ----------
    message : str
        What is wrong and, where it helps, what to do.
    path : str, optional
        The file (or capture folder) the problem is in.
    line : int, optional
        1-based line number within ``path``.
    """

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None):
        super().__init__(message)
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line

    def one_line(self) -> str:
        """The single line a command prints: ``path:line: message``."""
        where = ""
        if self.path is not None:
            where = self.path + (f":{self.line}" if self.line is not None else "") + ": "
        return (where + self.message).replace("\n", " ")


class InputError(PaintlightError):
    """A capture, collection or argument that cannot be used as given."""


class FitError(PaintlightError):
    """A fit that cannot be posed (e.g. fewer lights than parameters)."""


class CatalogError(PaintlightError):
    """Unknown asset, version or tag; a database that is not a paintlight catalog."""
