"""Errors the command line turns into one line and exit status 2.

In a module of its own: ``python -m thex_sitl.cli`` runs the CLI module as ``__main__``, and a
class defined there would not be the one that ``bridge`` code imports and raises."""


class UserError(Exception):
    """A mistake the user can fix: printed as one line, exit status 2, no traceback."""
