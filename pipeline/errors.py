"""The project's own error types: every failure a user can cause names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """A problem the user can fix; the CLI prints it without a traceback and exits non-zero."""


class InputError(PipelineError):
    """Unreadable or malformed input. Always names the offending file (and offset where known)."""

    def __init__(self, path: str | Path, problem: str, offset: int | None = None):
        self.path = Path(path)
        self.problem = problem
        self.offset = offset
        where = f"{self.path}" if offset is None else f"{self.path} at byte {offset}"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # raised in a worker process, re-raised in its parent
        return type(self), (self.path, self.problem, self.offset)


class ParamsError(PipelineError):
    """Invalid settings in params.yaml or on the command line; lists every problem at once.

    ``problems``: one line per problem (``section.key: what is wrong``), or a single message."""

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__(problems if isinstance(problems, str)
                         else "invalid settings:\n  " + "\n  ".join(self.problems))

    def __reduce__(self):
        return type(self), (self.problems if self.args[0] != self.problems[0] else self.args[0],)
