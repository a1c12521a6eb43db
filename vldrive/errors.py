"""The model core's one error for bad input: a `ValueError` that names the field.

The core knows nothing of transports; the service turns a `FieldError` into INVALID_ARGUMENT
with the same field and message, the training data path into an error naming the files.
"""
from __future__ import annotations


class FieldError(ValueError):
    """``str(e)`` is ``"{field}: {message}"``; ``e.field`` is the dotted field name."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = f"{field}: {message}"
