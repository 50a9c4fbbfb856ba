"""Errors that reach a user as one clear line (the CLI prints them, exit status 2), and their `did you mean`."""


class QtsdError(Exception):
    """Base of every error qtsd reports to a user without a traceback."""


class ConfigError(QtsdError):
    """A configuration or scenario file is unreadable or breaks a rule."""


class DesignError(ConfigError):
    """The configured model cannot give an offset-free controller (observability, controllability, ...)."""


def closest(word: str, choices) -> str | None:
    """The choice closest to a mistyped ``word``, or None when none is close.

    difflib's ratio at its default cutoff (0.6): a typo or a missing letter matches, a different word does not.
    """
    from difflib import get_close_matches  # only on the way to an error message

    close = get_close_matches(str(word), [str(c) for c in choices], n=1)
    return close[0] if close else None


def did_you_mean(word: str, choices, prefix: str = "") -> str:
    """``"; did you mean `x`?"`` for the choice closest to ``word``, or "" (qtsd.errors.closest).

    ``prefix`` goes before the choice as shown (the table of a key: ``controller.``).
    """
    close = closest(word, choices)
    return f"; did you mean `{prefix}{close}`?" if close else ""
