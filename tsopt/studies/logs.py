"""Progress of the Python API: the optimizers and studies log to the ``"tsopt"`` logger.

The command line configures logging through Hydra; from Python nothing is printed unless the
``"tsopt"`` logger has a handler. :func:`show_progress` attaches one (the same one-line-per-
iteration messages as ``tsopt ...`` prints); a script that configures logging itself need not
call it.
"""

from __future__ import annotations

import logging
import sys

_HANDLER_NAME = "tsopt.show_progress"


def show_progress(level: int | str = logging.INFO, stream=None) -> logging.Handler:
    """Print tsopt's progress messages (optimizer iterations, study phases) to ``stream``.

    Args:
        level: ``logging.INFO`` (one line per iteration, default), ``logging.DEBUG`` (also every
            batched solve) or ``logging.WARNING`` (quiet again).
        stream: where to write (default ``sys.stderr``).

    Returns:
        The handler (calling this again replaces it rather than adding a second one).
    """
    logger = logging.getLogger("tsopt")
    for h in list(logger.handlers):
        if h.get_name() == _HANDLER_NAME:
            logger.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    logger.addHandler(handler)
    logger.setLevel(level)
    return handler
