"""Errors that are the user's to fix.

A :class:`UserError` is printed by the CLI as one line (``dozervision: error: ...``) and the
process exits with code 2; it never shows a traceback. Its message names the file or option
and says what is wrong.
"""


class UserError(Exception):
    """Bad input from the user: a file, an option or a data set that cannot be used."""

    exit_code = 2
