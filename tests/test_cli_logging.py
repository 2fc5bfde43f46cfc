"""The CLI's log handler follows sys.stderr: a command run in-process (a test runner, a notebook) swaps stderr
for a buffer and closes it; records logged afterwards must still be written, not fail on the closed stream."""

from __future__ import annotations

import io
import logging
import sys

from wildnav.clikit import setup_logging


def test_records_after_the_setup_streams_closure_go_to_the_current_stderr(capsys) -> None:
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    swapped = io.StringIO()
    try:
        real, sys.stderr = sys.stderr, swapped
        setup_logging(verbose=1)
        logging.getLogger("wildnav.test").info("during the command")
        sys.stderr = real
        swapped.close()  # what a test runner does with the command's stderr
        logging.getLogger("wildnav.test").warning("after the command")
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    err = capsys.readouterr().err
    assert "WARNING wildnav.test: after the command" in err
    assert "Logging error" not in err and "closed file" not in err
