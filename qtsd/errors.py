"""Errors that reach a user as one clear line (the CLI prints them, exit status 2)."""


class QtsdError(Exception):
    """Base of every error qtsd reports to a user without a traceback."""


class ConfigError(QtsdError):
    """A configuration or scenario file is unreadable or breaks a rule."""


class DesignError(ConfigError):
    """The configured model cannot give an offset-free controller (observability, controllability, ...)."""
