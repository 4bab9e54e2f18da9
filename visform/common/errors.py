"""Errors that the command line reports as one line and exit status 2."""


class InputError(Exception):
    """Bad user input: a file, field or value at fault. The message names it."""
