"""The package's exception types.

Every error a user can cause by what they type or the files they give derives from
`UserError`: the CLI prints it as one line, `jaxwbc: error: ...`, and exits with
status 2 (as argparse does for bad arguments). Anything else is a bug and keeps its
traceback.
"""


class UserError(Exception):
    """An expected error caused by the user's input; its message is one line."""


class ConfigError(UserError, ValueError):
    """A configuration value is outside what jaxwbc accepts.

    The message names the field, the value given and the allowed range, so that bad input
    is caught eagerly, in Python, before anything is traced or compiled.
    """

    def __init__(self, field: str, value: object, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={value!r}: {allowed}")


class FileError(UserError, OSError):
    """A file the user named cannot be read or written, or is not the format it should be."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ArtifactError(UserError, ValueError):
    """An exported artifact failed one of the checks of `export.load`; the message says which."""
