"""``fcpd-stepper``: run the stepper agent on a Raspberry Pi (or anywhere, simulated).

Examples::

    fcpd-stepper tcp://0.0.0.0:7011 --backend pigpio --step-pin 18 --dir-pin 23
    fcpd-stepper serial:///dev/ttyGS0?baudrate=921600 --backend pigpio --step-pin 18 ...
    fcpd-stepper tcp://127.0.0.1:7011 --backend sim      # no hardware

A ``tcp://`` URL is listened on (the PC connects); a ``serial://`` device is opened.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Sequence

import structlog

from fcpd.drivers.endpoint import endpoint_for_url
from fcpd.drivers.url import LinkUrlError
from fcpd.stepper_agent.agent import AgentLimits, StepperAgent
from fcpd.stepper_agent.backends import SimulatedStepper, StepperBackend

log = structlog.get_logger("fcpd.stepper")
_DEFAULTS = AgentLimits()


def _positive_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.1 <= value <= 10_000:
        raise argparse.ArgumentTypeError(f"must be 0.1-10000 ms (got {text})")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fcpd-stepper", description="fcpd's stepper agent (docs/protocols.md).")
    p.add_argument("url", help="tcp://HOST:PORT to listen on, or serial:///dev/X?baudrate=N")
    p.add_argument("--backend", choices=("sim", "pigpio"), default="sim",
                   help="sim: no hardware; pigpio: Raspberry Pi hardware PWM (extra 'pi')")
    p.add_argument("--step-pin", type=int, default=18, help="hardware-PWM GPIO (12/13/18/19)")
    p.add_argument("--dir-pin", type=int, default=23)
    p.add_argument("--enable-pin", type=int, default=None)
    p.add_argument("--enable-active-high", action="store_true",
                   help="the driver's enable input is active high (default: active low)")
    p.add_argument("--pigpio-timeout-ms", type=_positive_ms, default=20.0,
                   help="longest pigpiod round trip before the backend faults for good"
                   " (normally 0.1-0.2 ms; pigpio's own socket would wait forever)")
    p.add_argument("--max-rate", type=float, default=_DEFAULTS.max_rate_steps_s,
                   help="steps/s the agent never exceeds")
    p.add_argument("--max-accel", type=float, default=_DEFAULTS.max_accel_steps_s2,
                   help="steps/s² ramp limit")
    p.add_argument("--max-deadman-ms", type=int, default=_DEFAULTS.max_deadman_ms,
                   help="upper bound on the PC's dead-man time")
    p.add_argument("--tick-ms", type=float, default=_DEFAULTS.tick_s * 1e3,
                   help="ramp update period")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"),
                   default="info")
    return p


def make_backend(args: argparse.Namespace) -> StepperBackend:
    if args.backend == "pigpio":
        from fcpd.stepper_agent.gpio import PigpioStepper

        return PigpioStepper(args.step_pin, args.dir_pin, args.enable_pin,
                             enable_active_low=not args.enable_active_high,
                             call_timeout_s=args.pigpio_timeout_ms / 1e3)
    return SimulatedStepper(keep_history=False)


async def serve(agent: StepperAgent) -> None:
    """Run ``agent`` until SIGINT or SIGTERM; the motor is stopped on the way out."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    await agent.start()
    log.info("stepper agent serving", url=agent.endpoint.url,
             backend=type(agent.backend).__name__, max_deadman_ms=agent.limits.max_deadman_ms)
    try:
        await stop.wait()
    finally:
        await agent.close()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(
        getattr(logging, args.log_level.upper())))
    try:
        limits = AgentLimits(args.max_rate, args.max_accel, args.max_deadman_ms,
                             args.tick_ms * 1e-3)
        endpoint = endpoint_for_url(args.url)
        backend = make_backend(args)
    except (ValueError, LinkUrlError, RuntimeError) as exc:
        print(f"fcpd-stepper: {exc}", file=sys.stderr)
        return 2
    asyncio.run(serve(StepperAgent(endpoint, backend, limits)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
