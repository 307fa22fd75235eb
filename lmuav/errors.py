"""Errors that reach the user as one readable line (never a traceback)."""


class UserError(Exception):
    """A user mistake or bad input: the message names what and where."""
