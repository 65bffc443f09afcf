"""User-facing errors: one line that says what was wrong and what to do, exit code 2."""


class UserError(Exception):
    """Bad input from the user (a file, a name, a value). The CLI prints it as one line and exits 2."""

    exit_code = 2
