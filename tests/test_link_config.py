"""Link URLs and the [links] configuration: what is accepted, and the error messages."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from pydantic import ValidationError

from fcpd.config import FcpdConfig, _format_errors
from fcpd.drivers.config import LinksConfig, SensorLinkConfig, StepperLinkConfig
from fcpd.drivers.url import LinkUrlError, SerialUrl, TcpUrl, parse_link_url

REPO = Path(__file__).resolve().parent.parent


def test_urls() -> None:
    assert parse_link_url("serial:///dev/ttyUSB0?baudrate=921600") == SerialUrl(
        "/dev/ttyUSB0", 921600)
    assert parse_link_url("serial:///dev/serial/by-id/usb-FTDI-if00") == SerialUrl(
        "/dev/serial/by-id/usb-FTDI-if00", 115200)
    assert parse_link_url("tcp://10.0.0.5:7010") == TcpUrl("10.0.0.5", 7010)
    assert str(parse_link_url("tcp://[::1]:7010")) == "tcp://[::1]:7010"
    assert parse_link_url("tcp://0.0.0.0:0", allow_port_zero=True) == TcpUrl("0.0.0.0", 0)


@pytest.mark.parametrize(("url", "message"), [
    ("udp://h:1", "unknown scheme 'udp'"),
    ("serial://dev/ttyUSB0", "three slashes"),
    ("serial:///dev/ttyUSB0?baud=9600", "unknown option(s) baud"),
    ("serial:///dev/ttyUSB0?baudrate=fast", "baudrate must be a whole number"),
    ("tcp://host", "needs a host and a port"),
    ("tcp://host:99999", "port is not a number"),
    ("tcp://host:0", "port 0 is only for a server"),
    ("tcp://host:1/path", "nothing after it"),
    # Passed the checks once, then ended the link's task at its first connect.
    ("tcp://" + "a" * 64 + ".example:7010", "is not a valid host name"),
])
def test_bad_urls_say_what_is_wrong(url: str, message: str) -> None:
    with pytest.raises(LinkUrlError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_link_url(url)


def _errors(data: dict[str, object]) -> str:
    class _Wrap(FcpdConfig):  # [links] as the lead will hook it in
        links: LinksConfig = LinksConfig()

    with pytest.raises(ValidationError) as info:
        _Wrap.model_validate(data)
    return _format_errors("x.toml", info.value)


def test_config_errors_name_section_and_field() -> None:
    msg = _errors({"links": {"sensor": {"url": "udp://x:1"}}})
    assert "[links.sensor] url:" in msg and "unknown scheme" in msg
    msg = _errors({"links": {"stepper": {"url": "tcp://h:1", "deadman_ms": 0}}})
    assert "[links.stepper] deadman_ms:" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1", "baud": 5}}})
    assert "[links.sensor] baud: unknown key" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1", "tare": {"mode": "command"}}}})
    assert "[links.sensor.tare] command:" in msg
    # A bad escape: refused here (decoded at connect it failed in the link's listener,
    # the sensor was never tared, and fcpd started anyway).
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1",
                                        "tare": {"mode": "command", "command": "TARE\\x"}}}})
    assert "[links.sensor.tare] command: truncated \\xXX escape in 'TARE\\\\x'" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1",
                                        "tare": {"mode": "command", "command": "T\\u20ac"}}}})
    assert "[links.sensor.tare] command: ordinal not in range(256)" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1", "backoff_max_s": 5}}})
    assert "[links.sensor] backoff_max_s:" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1", "rate_hz": 2,
                                        "idle_timeout_s": 1.0}}})
    assert "[links.sensor] idle_timeout_s: must be 0 or at least 3 sample periods" in msg
    msg = _errors({"links": {"sensor": {"url": "tcp://h:1",
                                        "ascii": {"value_field": 1, "counter_field": 1}}}})
    assert "[links.sensor.ascii] counter_field: must differ" in msg


def test_a_serial_line_too_slow_for_the_traffic_is_said_not_refused() -> None:
    # At [control] rate_hz (1 kHz by default) the agent's 31-byte STATUS per FEED and per
    # heartbeat, and a binary sensor's 19-byte frame per sample. Said, not refused: a USB
    # CDC-ACM device ignores the baud rate (a first version refused such configs).
    def advice(links: dict[str, object]) -> list[str]:
        return FcpdConfig.model_validate({"links": links}).advisories()

    (note,) = advice({"stepper": {"url": "serial:///dev/ttyAMA0", "steps_per_mm": 400.0}})
    assert note.startswith("[links.stepper] url: baudrate=115200 carries 11520 bytes/s, and"
                           " 1020 frames/s of 31 bytes need 316200 baud")
    (note,) = advice({"sensor": {"url": "serial:///dev/ttyACM0"}})
    assert "USB CDC-ACM" in note and note.startswith("[links.sensor] url: baudrate=115200")
    assert advice({"sensor": {"url": "serial:///dev/ttyACM0?baudrate=230400"},
                   "stepper": {"url": "serial:///dev/ttyAMA0?baudrate=921600",
                               "steps_per_mm": 400.0}}) == []
    assert advice({"sensor": {"url": "serial:///dev/ttyACM0", "format": "ascii"},
                   "stepper": {"url": "tcp://10.0.0.5:7010", "steps_per_mm": 400.0}}) == []


def test_emulated_toml_links_section_validates() -> None:
    raw = tomllib.loads((REPO / "configs" / "emulated.toml").read_text())
    links = LinksConfig.model_validate(raw.pop("links"))
    assert isinstance(links.sensor, SensorLinkConfig)
    assert isinstance(links.stepper, StepperLinkConfig)
    assert links.stepper.deadman_ms * 1e-3 <= 5 / FcpdConfig.model_validate(raw).control.rate_hz
    FcpdConfig.model_validate(raw)  # the rest is an ordinary fcpd config


def test_a_heartbeat_slower_than_the_ack_timeout_is_refused() -> None:
    # The silence is judged at each heartbeat: ack_timeout_s 0.1 with heartbeat_s 1.0
    # disarmed after 0.98 s.
    from fcpd.drivers.config import StepperLinkConfig

    with pytest.raises(ValidationError, match="heartbeat_s: must be below ack_timeout_s"):
        StepperLinkConfig(url="tcp://127.0.0.1:1", heartbeat_s=1.0, ack_timeout_s=0.1)
