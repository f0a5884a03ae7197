"""What the MuJoCo tiers (robosuite, LIBERO) share: :func:`quiet` keeps the simulators' chatter out of progress bars."""
from __future__ import annotations

import contextlib
import io
import logging

__all__ = ["quiet"]


@contextlib.contextmanager
def quiet(*, stderr: bool = False):
    """Silences robosuite's INFO logs and the simulators' prints (and, with ``stderr=True``, their warnings).

    robosuite logs every controller load at INFO and prints warnings; LIBERO prints its task
    order and gym 0.26 warns on stderr at import.

    Example:
        >>> with quiet(stderr=True):
        ...     print("not shown")
        >>> logging.getLogger("robosuite_logs").level == logging.WARNING
        True
    """
    logging.getLogger("robosuite_logs").setLevel(logging.WARNING)
    err = contextlib.redirect_stderr(io.StringIO()) if stderr else contextlib.nullcontext()
    with contextlib.redirect_stdout(io.StringIO()), err:
        yield
