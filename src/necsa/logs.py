"""Where the library's messages go: the ``logging`` logger ``necsa`` and its children.

Library code never prints. A warning (a directory's unfinished run continued, a damaged checkpoint
passed over) or a note (the auto abstraction's choice) is a log record; the command line and a
sweep's worker processes show them with :func:`show_messages`, and a Python caller keeps logging's
defaults (warnings on stderr) or configures ``logging.getLogger("necsa")`` as it likes.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["show_messages"]


class _MessageLine(logging.Handler):
    """A record as ``necsa: MESSAGE`` on the stderr of the moment (a test's captured one included),
    written through tqdm so that a progress bar is redrawn below the line, not cut by it."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(f"necsa: {record.getMessage()}", file=sys.stderr)
        except Exception:  # logging's contract: a failed emit is reported, never raised
            self.handleError(record)


def show_messages(level: int = logging.INFO) -> None:
    """Show the library's messages from ``level`` up on stderr, once however often it is called."""
    log = logging.getLogger("necsa")
    if not any(isinstance(h, _MessageLine) for h in log.handlers):
        log.addHandler(_MessageLine())
    log.setLevel(level)
