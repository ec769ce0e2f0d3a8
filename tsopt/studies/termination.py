"""A scheduler's SIGTERM or a user's Ctrl-C during a run (see :mod:`tsopt.cli`).

The signal handler raises :class:`Terminated` where the run is, and also records it here:
when the signal lands inside a callback from compiled code (numba unpickling its constants, an
``objmode`` block) the exception reaches Python as a ``SystemError`` instead, and whoever
catches that asks :func:`pending` whether the run was in fact terminated. When the signal lands
while a finalizer runs (a ``__del__``, a weakref callback, a generator's close), CPython prints
the handler's exception as "Exception ignored" and the run goes on: :func:`check`, called at
every iteration of every run and by the CLI after the run, raises it again.
"""

from __future__ import annotations

import signal

_PENDING: list[Terminated] = []


class Terminated(BaseException):
    """Raised by the signal handler so that the run unwinds through ``run`` (which writes
    failed.json) like any error. A BaseException, so that no ``except Exception`` on the way
    swallows it."""

    def __init__(self, signum: int, output_dir: str) -> None:
        self.signum = signum
        super().__init__(f"terminated by signal {signum} ({signal.Signals(signum).name}); resume with "
                         f"resume={output_dir} (checkpoints: every L-BFGS-B iteration, every checkpoint_every "
                         "CMA-ES generations)")


def raise_terminated(signum: int, output_dir: str) -> None:
    err = Terminated(signum, output_dir)
    _PENDING.append(err)
    raise err


def pending() -> Terminated | None:
    """The termination this process received, if any."""
    return _PENDING[-1] if _PENDING else None


def check(*_) -> None:
    """Raise the termination this process received if it has not ended the run (its exception was
    lost in a finalizer); the signature takes and ignores an iteration callback's arguments."""
    if _PENDING:
        raise _PENDING[-1]


def reset() -> None:
    """Forget the terminations of earlier runs in this process (the CLI starts each run with it)."""
    _PENDING.clear()
