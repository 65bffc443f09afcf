"""User-facing errors: one line that says what was wrong and what to do, exit code 2."""


class UserError(Exception):
    """Bad input from the user (a file, a name, a value). The CLI prints it as one line and exits 2."""

    exit_code = 2


class WorldConnectionLost(Exception):
    """A world's server stopped answering and bounded reconnects failed (or a sensor stopped delivering).

    Not the user's input: training catches it, saves a checkpoint (`last/`) and exits with `exit_code`
    and this one-line message, so that `vlmrl train --resume RUN_DIR` continues once the server is back.
    """

    exit_code = 3
