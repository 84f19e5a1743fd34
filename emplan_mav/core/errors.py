"""Errors whose fault lies with the author of a file the core reads: a mission, or the
daemon's configuration (both read by :mod:`emplan_mav.core.strict_yaml`)."""

from __future__ import annotations


class MissionError(ValueError):
    """A mission (or config) file is invalid.

    Carries where (file, 1-based line and column) and what (the dotted field path, and what
    was expected). ``str()`` reads ``file:line:col: field.path: message``.
    """

    def __init__(self, message: str, *, source: str = "<mission>", line: int | None = None,
                 column: int | None = None, field: str = "") -> None:
        self.message = message
        self.source = source
        self.line = line
        self.column = column
        self.field = field
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = self.source
        if self.line is not None:
            where += f":{self.line}"
            if self.column is not None:
                where += f":{self.column}"
        field = f" {self.field}:" if self.field else ""
        return f"{where}:{field} {self.message}"
