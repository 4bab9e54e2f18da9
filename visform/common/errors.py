"""Errors that the command line reports as one line and exit status 2, and
the output-folder check that raises one before any work starts."""

from pathlib import Path


class InputError(Exception):
    """Bad user input: a file, field or value at fault. The message names it.
    Library code names a function's parameter (``log_format 'x': ...``) and
    passes it as `parameter`; the command line shows that parameter as its
    flag (``--log-format 'x': ...``)."""

    def __init__(self, message: str, parameter: str | None = None):
        super().__init__(message)
        self.parameter = parameter

    def as_flag(self) -> str:
        """The message with a leading `parameter` written as its flag."""
        text = str(self)
        p = self.parameter
        if p and text.startswith(p) and text[len(p):len(p) + 1] in (" ", ":"):
            return "--" + p.replace("_", "-") + text[len(p):]
        return text


def check_writable(out: Path, parameter: str = "out") -> None:
    """InputError naming `parameter` when `out` cannot be made or written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".visform-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{parameter} {out}: cannot write there: {exc.strerror or exc}", parameter) from None
