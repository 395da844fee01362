"""Errors that reach the user.

An :class:`InputError` is a problem with something the user gave us (a file, a field, an
argument). The command line prints ``str(error)`` as one line and exits with code 2; library
callers catch it like any ``ValueError``.
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: names where (file, field) and what is wrong, in one line."""

    def __init__(self, problem: str, *, file: str | Path | None = None, field: str | None = None):
        self.problem = problem
        self.file = None if file is None else str(file)
        self.field = field
        super().__init__(self._line())

    def _line(self) -> str:
        where = ": ".join(part for part in (self.file, self.field) if part)
        text = f"{where}: {self.problem}" if where else self.problem
        return " ".join(text.split())  # always one line

    def at(self, *, file: str | Path | None = None, field: str | None = None) -> InputError:
        """The same problem, located in ``file`` and/or under ``field`` (prefixed)."""
        if self.field is None:
            new_field = field
        else:
            new_field = f"{field}.{self.field}" if field else self.field
        return InputError(self.problem, file=file if file is not None else self.file,
                          field=new_field)
