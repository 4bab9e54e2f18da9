"""Errors that the command line reports as one line and exit status 2."""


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
