"""structlog set-up: JSON lines when stdout is not a TTY (journald, pipes, CI), readable
lines on a TTY. Logs go to stderr, so stdout stays free for output (``--json``)."""

from __future__ import annotations

import logging
import sys
from typing import Any, TextIO

import structlog

from fcpd import jsonsafe
from fcpd.config import LogConfig
from fcpd.logs_ratelimit import RateLimitRepeats


class _CurrentStderr:
    """Whatever ``sys.stderr`` is at the time of writing (it may be replaced after set-up)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


def configure_logging(cfg: LogConfig, stream: TextIO | None = None) -> None:
    """Route structlog to ``stream`` (the current stderr by default) at the configured level."""
    out: Any = stream or _CurrentStderr()
    # "auto" follows stdout, as a service manager or a pipe sees the daemon: JSON lines
    # under systemd/journald or `| jq`, readable text on a terminal.
    use_json = cfg.format == "json" or (cfg.format == "auto" and not sys.stdout.isatty())
    renderer: structlog.typing.Processor = (
        # Strict JSON (a NaN field as null): jq and journald's JSON readers refuse NaN.
        structlog.processors.JSONRenderer(serializer=jsonsafe.dumps)
        if use_json
        else structlog.dev.ConsoleRenderer(colors=out.isatty())
    )
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            # Repeating warnings would flood the journal (docs/observability.md).
            RateLimitRepeats(),
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(
            logging.getLevelNamesMapping()[cfg.level.upper()]
        ),
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=False,
    )
