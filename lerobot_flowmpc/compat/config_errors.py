"""Config validation messages that reach the user through LeRobot's CLI parser.

draccus (0.11) turns a `ValueError` or `TypeError` raised by a config's `__post_init__` into "Couldn't
instantiate class X using the given arguments." and drops the message (`draccus.parsers.decoding.
decode_dataclass`), so `lerobot-train --policy.gamma=2` would never say what is wrong. `reports_errors`
wraps a `__post_init__`: while draccus is decoding (a `draccus.*` frame is on the stack), the message is also
written to stderr as one line, ``error: <Config>: <message>``, before the exception goes on unchanged.
Configs built in Python raise exactly as before and print nothing.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

# What draccus swallows (the `except` of `decode_dataclass`); other exceptions reach the user anyway.
SWALLOWED: tuple[type[Exception], ...] = (TypeError, ValueError)
_REPORTED = "_flowmpc_reported"


def decoding_in_draccus() -> bool:
    """True when the calling code runs inside a draccus parse (a `draccus` module frame is on the stack)."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_globals.get("__name__", "").partition(".")[0] == "draccus":
            return True
        frame = frame.f_back
    return False


def reports_errors(post_init: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a config's `__post_init__` so that draccus cannot swallow its message (module docstring)."""

    @functools.wraps(post_init)
    def wrapper(self, *args, **kwargs):
        try:
            return post_init(self, *args, **kwargs)
        except SWALLOWED as e:
            if decoding_in_draccus() and not getattr(e, _REPORTED, False):
                name = type(self).__name__
                message = str(e) if str(e).startswith(name) else f"{name}: {e}"
                print(f"error: {message}", file=sys.stderr, flush=True)
                setattr(e, _REPORTED, True)  # a config nested in another is reported once
            raise

    return wrapper


def already_reported(error: BaseException) -> bool:
    """Whether `reports_errors` printed `error` or an exception it was raised from."""
    link: BaseException | None = error
    while link is not None:  # draccus nests: DecodingError <- ParsingError <- the config's ValueError
        if getattr(link, _REPORTED, False):
            return True
        link = link.__cause__ or link.__context__
    return False


def parse_failure(error: BaseException) -> SystemExit:
    """The `SystemExit` for a failed parse in this package's CLIs: a bare exit status 1 when `reports_errors`
    already printed the cause, else one line, ``error: <message>``. For a config that could not be built
    ("Couldn't instantiate class ...") the message is that of the error its `__post_init__` raised; for a
    value that could not be decoded, draccus's line naming the flag plus the reason it hides."""
    import draccus

    if already_reported(error):
        return SystemExit(1)
    err = error
    while (
        isinstance(err, draccus.utils.ParsingError)
        and not isinstance(err, draccus.utils.DecodingError)
        and (err.__cause__ or err.__context__) is not None
    ):
        err = err.__cause__ or err.__context__
    text = str(err).strip()
    line = text.splitlines()[0] if text else type(err).__name__
    cause = err.__cause__ if isinstance(err, draccus.utils.DecodingError) else None
    if cause is not None and str(cause) and str(cause) not in line:
        line += f" ({str(cause).splitlines()[0]})"
    return SystemExit(f"error: {line}")
