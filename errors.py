"""The one user-facing error type of TriFlow.

Every stage raises :class:`TriflowError` with a message meant for the person who
pressed the button; operators turn it into ``self.report({'ERROR'}, msg)`` and the
CLI prints it and exits with status 2. Nothing else is caught.
"""


class TriflowError(Exception):
    """A clear, user-facing problem with the input or the request."""
