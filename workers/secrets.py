"""Secrets that must never be written out: API keys, redacted wherever text leaves the process.

A backend that holds a secret registers it (:func:`register_secret`); every
text that may carry it — an error body a server echoed, a log line, a
traceback — goes through :func:`redact` before anyone sees it. The service's
logging installs :class:`RedactingFilter`, so a secret that reaches a log
record by any path still comes out as ``[redacted]``.
"""

from __future__ import annotations

import logging
import threading
from typing import Final

__all__ = ["REDACTED", "RedactingFilter", "redact", "register_secret"]

REDACTED: Final = "[redacted]"
#: Shorter values are not secrets worth the false positives of redacting them.
_MIN_LEN: Final = 8

_lock = threading.Lock()
_secrets: set[str] = set()


def register_secret(value: str | None) -> None:
    """Redact ``value`` from now on (no-op for None or very short values)."""
    if value and len(value) >= _MIN_LEN:
        with _lock:
            _secrets.add(value)


def redact(text: str) -> str:
    """``text`` with every registered secret replaced by ``[redacted]``."""
    with _lock:
        secrets = sorted(_secrets, key=len, reverse=True)  # longest first: no partial leftovers
    for s in secrets:
        if s in text:
            text = text.replace(s, REDACTED)
    return text


class RedactingFilter(logging.Filter):
    """Rewrites each record's message (and traceback) with secrets redacted."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        if record.exc_info:
            text = logging.Formatter().formatException(record.exc_info)
            record.exc_text, record.exc_info = redact(text), None
        elif record.exc_text:
            record.exc_text = redact(record.exc_text)
        return True
