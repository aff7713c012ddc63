"""User-facing errors.

A :class:`ToolkitError` carries a message meant for the person at the terminal: the ``toolkit``
command prints it on one line as ``error: <message>`` and exits with status 2, without a traceback.
Library functions raise plain ``ValueError``/``TypeError`` for programming errors (wrong shapes,
bad arguments); the command-line layer raises ``ToolkitError`` for bad files and bad input data.
"""


class ToolkitError(Exception):
    """A user-facing error: the CLI prints its message on one line and exits non-zero.

    Example:
        >>> from toolkit.cli import main
        >>> main(["eval", "no/such/checkpoint.pt"])   # prints "error: no such checkpoint: ..." to stderr
        2
    """
