"""The package's exception types."""


class ConfigError(ValueError):
    """A configuration value is outside what jaxwbc accepts.

    The message names the field, the value given and the allowed range, so that bad input
    is caught eagerly, in Python, before anything is traced or compiled.
    """

    def __init__(self, field: str, value: object, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={value!r}: {allowed}")
