"""Notices: a fallback the library took (a model of another plant, the shipped settings for
a root that has none), said once where it happens as a ``warnings`` warning of its own
category, so a caller can filter, record or raise it (``warnings.simplefilter("error",
Notice)``) and the ``piwan`` command prints its text alone on stderr."""

from __future__ import annotations

import warnings


class Notice(UserWarning):
    """A fallback the library took; its text starts with ``notice:``."""


def notice(text: str, taken: list | None = None) -> None:
    """Warn ``text`` (a ``Notice``); ``taken``, when given, collects it for a record of what
    was resolved (every notice is recorded, even one the warnings filter shows only once)."""
    if taken is not None:
        taken.append(text)
    warnings.warn(text, Notice, stacklevel=3)


def show_plainly() -> None:
    """Print a ``Notice``'s text alone on stderr (the command line's form: no file, no line);
    every other warning as ``warnings`` shows it."""
    import sys

    shown = warnings.showwarning
    if getattr(shown, "_piwan_plain", False):
        return

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, Notice):
            print(str(message), file=sys.stderr if file is None else file)
        else:
            shown(message, category, filename, lineno, file, line)

    show._piwan_plain = True
    warnings.showwarning = show
