"""Logs as JSON lines: one object per line on stderr, for the service's own loggers (`dspp.*`)
and uvicorn's (`uvicorn`, `uvicorn.error`: start-up, shutdown, tracebacks). uvicorn's own
access line is switched off: the request line is ours (service/middleware.py), with the fields
an operator filters on. The fields are listed in docs/logs.md.

Lines are formatted where they are logged and written by a thread of their own: a write on the
event loop lets go of the GIL and waits to get it back from a busy model thread (0.7 ms a
request under load).
"""

import atexit
import contextvars
import logging
import queue
import sys
import traceback
from datetime import UTC, datetime
from logging.handlers import QueueHandler, QueueListener

import orjson

# The id of the request being handled, set by the request middleware; every line logged while
# it runs (in the event loop or in a thread that run_in_threadpool started) carries it.
REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id",
                                                                        default=None)
# Attributes every LogRecord has: anything else given in `extra=` becomes a field of the line.
_RECORD_ATTRIBUTES = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "taskName"}
_LOGGERS = ("dspp", "uvicorn")


def timestamp(created: float) -> str:
    """ISO 8601 in UTC with milliseconds: 2026-12-14T09:06:13.123Z."""
    return datetime.fromtimestamp(created, UTC).isoformat(timespec="milliseconds")[:-6] + "Z"


class JsonFormatter(logging.Formatter):
    """{"timestamp", "level", "logger", "message", "request_id"?, ...extra fields,
    "exception"?} on one line; a traceback is one string field, never extra lines."""

    def format(self, record: logging.LogRecord) -> str:
        line = {"timestamp": timestamp(record.created), "level": record.levelname.lower(),
                "logger": record.name, "message": record.getMessage()}
        request_id = getattr(record, "request_id", None) or REQUEST_ID.get()
        if request_id:
            line["request_id"] = request_id
        for key, value in vars(record).items():
            if key not in _RECORD_ATTRIBUTES and key not in line and key != "color_message":
                line[key] = value
        if record.exc_info:
            line["exception"] = "".join(traceback.format_exception(*record.exc_info)).rstrip()
        return orjson.dumps(line, default=str).decode()  # 0.4 us a line; json.dumps 6.2


class _Handler(QueueHandler):
    """Formats in the caller's thread (so the request id of its context is seen) and hands the
    finished line to the writer thread."""

    def prepare(self, record: logging.LogRecord) -> logging.LogRecord:
        line = self.format(record)
        return logging.makeLogRecord({"msg": line, "levelno": record.levelno,
                                      "levelname": record.levelname, "name": record.name})


_installed: _Handler | None = None


def configure_logging() -> None:
    """JSON lines for `dspp.*` and `uvicorn.*` on stderr, and no `uvicorn.access` line.
    Idempotent, and meant to run after uvicorn has configured its loggers: the app module calls
    it, and every worker imports the app after that."""
    global _installed
    if _installed is None:
        records: queue.SimpleQueue = queue.SimpleQueue()
        writer = logging.StreamHandler(sys.stderr)
        writer.setFormatter(logging.Formatter("%(message)s"))
        listener = QueueListener(records, writer)
        listener.start()
        atexit.register(listener.stop)
        _installed = _Handler(records)
        _installed.setFormatter(JsonFormatter())
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.handlers = [_installed]
        logger.propagate = False
        if logger.level == logging.NOTSET:
            logger.setLevel(logging.INFO)
    uvicorn_error = logging.getLogger("uvicorn.error")
    uvicorn_error.handlers, uvicorn_error.propagate = [], True  # to "uvicorn", above
    access = logging.getLogger("uvicorn.access")
    access.handlers, access.propagate, access.disabled = [], False, True


def uvicorn_log_config(level: str = "info") -> dict:
    """A `log_config` for uvicorn.run: the same JSON lines from the first line on, also in the
    supervisor process of several workers, which never imports the app."""
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"json": {"()": JsonFormatter}},
        "handlers": {"stderr": {"class": "logging.StreamHandler", "formatter": "json",
                                "stream": "ext://sys.stderr"}},
        "loggers": {
            "uvicorn": {"handlers": ["stderr"], "level": level.upper(), "propagate": False},
            "uvicorn.error": {"level": level.upper()},
            "uvicorn.access": {"handlers": [], "level": "CRITICAL", "propagate": False},
        },
    }
