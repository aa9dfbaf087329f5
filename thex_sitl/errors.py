"""Errors the command line turns into one line and exit status 2; any other exception is a
bug and ends in a traceback with its cause.

In a module of its own, importing nothing: the lowest layers (a vehicle or task file's errors)
derive from these, and ``python -m thex_sitl.cli`` runs the CLI module as ``__main__``, where a
class defined would not be the one that ``bridge`` code imports and raises."""


class UserError(Exception):
    """A mistake the user can fix: printed as one line, exit status 2, no traceback."""


class InputError(UserError, ValueError):
    """A file or value the user gave that cannot be used (a vehicle, task, campaign or controller
    file, a simulator's ground and spawn): ``thex-sitl: error: <file and key>``. A ValueError
    too, as it was before it was told apart from the program's own ValueErrors."""
