"""Settings for tests that run the daemon on the real clock."""

from __future__ import annotations

# A CI box that may be loaded holds the sample-clock thread up for a few ms, or the 1 kHz
# loop for 10-21 ms (seen in CI: a 2-core box in about 1 run in 20). Tests about
# something else (the service's lifecycle, Ctrl-C, sdnotify, tuning in a worker) must not
# fault on that; tests/test_guard.py tests the dropout and overrun rules themselves, and
# the production defaults stay as they are.
REALTIME_GUARD: dict[str, int] = {"dropout_periods": 200, "overrun_burst_cycles": 200}
# The same as the lines of a ``[guard]`` table, for a config file.
REALTIME_GUARD_TOML = "".join(f"{k} = {v}\n" for k, v in REALTIME_GUARD.items())
