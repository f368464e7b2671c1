"""The one root of every error the project raises about its inputs.

Readers, configs, datasets, the simulator and the output folder raise subclasses of
:class:`UrbanNavError`; the CLI catches it once and prints ``error: FILE[:LINE]: message`` with
exit code 2 (evo's one-exception-root model). It subclasses ``ValueError`` so library callers
that caught ``ValueError`` keep working.
"""

from __future__ import annotations

from pathlib import Path


class UrbanNavError(ValueError):
    """Bad input: a file, a folder, a setting or a combination of them the project cannot use.

    ``path`` (the offending file or folder) and ``line`` (1-based) are optional. When ``path``
    is given and the message does not already name it, ``str()`` prefixes ``PATH[:LINE]: ``.
    """

    def __init__(
        self, message: str = "", path: Path | str | None = None, line: int | None = None
    ) -> None:
        super().__init__(message)
        self.message = str(message)
        self.path = Path(path) if path is not None else None
        self.line = line

    def __str__(self) -> str:
        if self.path is None or str(self.path) in self.message:
            return self.message
        where = f"{self.path}:{self.line}" if self.line is not None else str(self.path)
        return f"{where}: {self.message}"
