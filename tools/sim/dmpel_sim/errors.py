"""User-facing errors: one lower-case line, optional hint lines, non-zero exit."""


class SimError(Exception):
    """An error the CLI reports as `error: <message>` (plus `hint:` lines)."""

    def __init__(self, message, hint=None):
        super().__init__(message)
        self.message = message
        self.hint = hint
