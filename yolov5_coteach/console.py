"""Running the package's command-line tools: their output piped into ``head`` or ``less`` ends them quietly."""

from __future__ import annotations

import os
import sys


def run(main, *args):
    """Call ``main(*args)`` as a command: if the reader of stdout goes away (``... | head``), exit with status 1 and
    no traceback, as Python's own documentation recommends for a closed pipe (``signal`` docs, "Note on SIGPIPE").
    The tools print their summary after their outputs are written, so a closed pipe never loses work."""
    try:
        out = main(*args)
        sys.stdout.flush()  # inside the try: the interpreter's own final flush would raise outside it
        return out
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's flush now writes nowhere
        sys.exit(1)
