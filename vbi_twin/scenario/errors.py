"""The scenario error type: one line naming the dotted field and what is allowed."""

from __future__ import annotations

__all__ = ['ScenarioError']


class ScenarioError(ValueError):
    """Invalid scenario input.

    ``field`` is the dotted path of the offending field (``vehicles[0].speed``); ``message`` says what is
    allowed and what was given. ``str(error)`` is ``'<field>: <message>'``, one line.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f'{field}: {message}')
        self.field = field
        self.message = message
