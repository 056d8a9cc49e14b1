"""Errors raised while decoding wire messages.

Every failure of :func:`schemas.codec.decode` is a :class:`SchemaError`, so a
consumer that reads untrusted bytes off the bus needs one ``except`` clause.
msgpack and numpy exceptions are translated at the boundary (``from None``)
and never reach the consumer.

``SchemaError`` derives from ``ValueError`` because every one of them means
"these bytes are bad input".
"""

from __future__ import annotations

__all__ = [
    "MalformedMessageError",
    "SchemaError",
    "UnexpectedSchemaError",
    "UnknownSchemaError",
    "UnsupportedVersionError",
]


class SchemaError(ValueError):
    """Base of every decoding error in ``schemas``."""


class UnknownSchemaError(SchemaError):
    """The envelope names a schema this build does not know (e.g. ``"travmap/Nope"``)."""


class UnexpectedSchemaError(SchemaError):
    """A valid message, but not the type the caller asked for with ``expect=``."""


class UnsupportedVersionError(SchemaError):
    """The envelope's version is newer than this build understands: upgrade the consumer."""


class MalformedMessageError(SchemaError):
    """Not a valid message: garbage bytes, a missing field, wrong dtype/shape, truncated data."""
