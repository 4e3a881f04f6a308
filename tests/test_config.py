"""Config: the embedded default, TOML loading and errors that name file, section and field."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

from fcpd.config import (
    PAPER_HAND_TUNING,
    BoundsConfig,
    ConfigError,
    FcpdConfig,
    TunerConfig,
    default_config_text,
    dump_config,
    load_config,
    load_default_config,
    parse_config,
)

REPO = Path(__file__).resolve().parent.parent


def test_embedded_default_is_the_repository_file_and_spells_out_the_defaults() -> None:
    assert default_config_text() == (REPO / "configs" / "simulate.toml").read_text()
    # Every default, except that the simulation starts from the paper's hand tuning, as
    # the paper does, where a config without gains starts with a relay autotune.
    paper = FcpdConfig(tuner=TunerConfig(initial="manual", manual_gains=PAPER_HAND_TUNING))
    assert load_default_config() == paper
    assert FcpdConfig().first_controller == "relay"
    # ... and spells out every key ([tuner] restarts_until_n was missing: found by review),
    # but the links, which have no defaults.
    from pydantic import BaseModel

    raw = tomllib.loads((REPO / "configs" / "simulate.toml").read_text())
    missing: list[str] = []

    def walk(model: type[BaseModel], table: dict[str, object], where: str) -> None:
        for name, info in model.model_fields.items():
            if name not in table:
                missing.append(where + name)
            elif isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
                sub = table[name]
                assert isinstance(sub, dict)
                walk(info.annotation, sub, f"{where}{name}.")

    walk(FcpdConfig, raw, "")
    assert missing == ["links"]


def test_dumped_config_loads_back_identically() -> None:
    cfg = load_default_config().with_overrides({"control": {"reference_n": 0.2},
                                                "sim": {"seed": 9}})
    assert parse_config(dump_config(cfg), "dumped") == cfg


def test_no_time_floor_is_zero_in_toml_and_written_back_as_zero() -> None:
    # TOML has no null: a Python config without the Kp-dependent floor (None) was written
    # out without the key, and its run folder's config.toml read back as 2 s (a review).
    cfg = FcpdConfig(tuner=TunerConfig.without_plant_assumptions())
    assert cfg.tuner.integral_time_max_s is None
    text = dump_config(cfg)
    assert "integral_time_max_s = 0.0" in text
    assert parse_config(text, "dumped") == cfg.resolved()
    assert parse_config("[tuner]\nintegral_time_max_s = 0\n", "c").tuner \
        .integral_time_max_s is None
    assert parse_config(dump_config(FcpdConfig()), "d").tuner.integral_time_max_s == 2.0


def test_a_path_with_a_nul_character_is_refused_by_the_check() -> None:
    # check-config said OK, and the print died of "embedded null byte" (a review).
    for section, key in (("run", "out_dir"), ("run", "interlock_path"), ("store", "path"),
                         ("store", "outbox_path"), ("status", "cookie_path"),
                         ("sim.motion", "gcode")):
        with pytest.raises(ConfigError, match=f"{key}: a path cannot contain a NUL"):
            parse_config(f'[{section}]\n{key} = "/tmp/a\\u0000b"\n', "c.toml")


def test_a_dumped_auto_config_records_the_first_controller_it_resolved_to() -> None:
    # A run folder's config.toml reruns the same print: "auto" is written as what it ran.
    for cfg, first in [(FcpdConfig(), "relay"),
                       (FcpdConfig(tuner=TunerConfig(manual_gains=PAPER_HAND_TUNING)),
                        "manual"),
                       (FcpdConfig().with_overrides({"window": {"duration_s": 2.0}}),
                        "manual")]:
        assert cfg.tuner.initial == "auto" and cfg.first_controller == first
        again = parse_config(dump_config(cfg), "dumped")
        assert again == cfg.resolved() and again.tuner.initial == first


def test_auto_runs_the_given_gains_else_a_relay_and_the_tuner_alone_the_hand_tuning(
        tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[tuner]\nxi = 0.01\n")  # no first controller named
    assert load_config(path).first_controller == "relay"
    path.write_text("[tuner.manual_gains]\nkp = 20\nki = 20\n")
    assert load_config(path).first_controller == "manual"
    path.write_text('[tuner]\ninitial = "manual"\n')  # manual, no gains: the paper's
    cfg = load_config(path)
    assert cfg.first_controller == "manual" and cfg.tuner.first_gains() == PAPER_HAND_TUNING
    # Too short a window for the relay (2 s skip): the relay's gentle gains, not the
    # paper's, written out as manual gains.
    path.write_text("[window]\nduration_s = 1.5\nsettle_s = 0.2\n")
    cfg = load_config(path)
    gentle = cfg.tuner.relay.warmup_gains
    assert cfg.first_controller == "manual" and cfg.tuner.first_gains() == gentle
    assert cfg.resolved().tuner.manual_gains == gentle
    # A Tuner on its own runs no relay window: "auto" starts on the gentle gains there,
    # and a harness may seed a relay's controller (seed_first).
    from fcpd.loop.gains import Gains
    from fcpd.tuner.bo import Tuner

    assert Tuner(TunerConfig(), seed=1).ask() == Gains(**gentle.model_dump())


def test_auto_checks_the_gains_it_will_run_against_the_box(tmp_path: Path) -> None:
    # It checked the paper's Kp = 50 (never run without manual gains) and let the relay's
    # warm-up gains outside the box through, so the run folder's config would not load.
    path = tmp_path / "c.toml"
    path.write_text("[tuner.bounds]\nkp = [0.0, 40.0]\n")
    assert load_config(path).first_controller == "relay"
    path.write_text("[tuner.bounds]\nkp = [10.0, 50.0]\n")
    with pytest.raises(ConfigError, match=r"relay.warmup_gains: kp = 5.0 is outside"
                                          r" bounds.kp \[10.0, 50.0\] \(initial = \"auto\""):
        load_config(path)


def test_empty_file_means_all_defaults(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert load_config(path) == FcpdConfig()


BAD_CONFIGS = [
    ("[guard]\nhard_limit_n = 1.0\n",
     "[guard] hard_limit_n: must be above the soft limit, soft_limit_factor x [control]"
     " reference_n = 1.05 N (got 1.0): with these limits the reference must stay below"
     " 0.286 N; for a larger one raise [guard] hard_limit_n (to what the hot end and the"
     " sensor safely take) or lower [guard] soft_limit_factor"),
    ("[guard]\ndropout_periods = 0\n",
     "[guard] dropout_periods: Input should be greater than or equal to 1 (got 0)"),
    ("[guard]\nsoft_limit_factor = 1.0\n",
     "[guard] soft_limit_factor: Input should be greater than 1 (got 1.0)"),
    ("[status]\nport = 70000\n",
     "[status] port: Input should be less than or equal to 65535 (got 70000)"),
    ("[run]\nhal = \"robot\"\n",
     "[run] hal: Input should be 'links' or 'simulated' (got 'robot')"),
    ("[control]\nrefrence_n = 0.3\n",
     "[control] refrence_n: unknown key (check the spelling)"),
    ("[control]\nrate_hz = 5000\n",
     "[control] rate_hz: Input should be less than or equal to 2000 (got 5000)"),
    ("[control]\nreference_n = -0.1\n",
     "[control] reference_n: Input should be greater than 0 (got -0.1)"),
    ("[window]\nduration_s = 5\nsettle_s = 6\n",
     "[window] settle_s: must be shorter than duration_s (5.0) (got 6.0)"),
    ("[tuner.bounds]\nkp = [10, 5]\n",
     "[tuner.bounds] kp: need 0 <= low < high (got [10.0, 5.0])"),
    ("[tuner]\nincumbent_margin = 1.0\n",
     "[tuner] incumbent_margin: Input should be less than 1 (got 1.0)"),
    ("[tuner]\nderivative_log_knee = -0.1\n",
     "[tuner] derivative_log_knee: Input should be greater than or equal to 0 (got -0.1)"),
    ("[tuner]\ninitial = \"best\"\n",
     "[tuner] initial: Input should be 'auto', 'manual', 'random' or 'relay' (got 'best')"),
    ("[sim.plant]\nn = \"abc\"\n", "[sim.plant] n: Input should be a valid number (got 'abc')"),
    # A TOML type mistake is named, not converted: lax mode read true as 1 (a fault at
    # once), false as 0 (the oscillation detector off), "8767" as a port.
    ("[guard]\nfrozen_samples = true\n",
     "[guard] frozen_samples: Input should be a valid integer (got True)"),
    ("[guard]\noscillation_rms_factor = false\n",
     "[guard] oscillation_rms_factor: Input should be a valid number (got False)"),
    ("[status]\nport = \"8767\"\n",
     "[status] port: Input should be a valid integer (got '8767')"),
    ("[store]\nenabled = 0\n", "[store] enabled: Input should be a valid boolean (got 0)"),
    ("[tuner.bounds]\nkp = [0, true]\n",
     "[tuner.bounds] kp[1]: Input should be a valid number (got True)"),
    ("[bogus]\nx = 1\n", "[top level] bogus: unknown key (check the spelling)"),
    ("[tuner.bounds]\nki = [0, \"fifty\"]\n",
     "[tuner.bounds] ki[1]: Input should be a valid number (got 'fifty')"),
    ("[tuner.manual_gains]\nkp = 80\n",
     "[tuner] manual_gains: kp = 80.0 is outside bounds.kp [0.0, 50.0]"),
    ("[tuner.manual_gains]\nkp = -1\n",
     "[tuner.manual_gains] kp: Input should be greater than or equal to 0 (got -1)"),
    ("[sim.motion]\ncorner_speed_mm_s = 200\n",
     "[sim.motion] corner_speed_mm_s: must be below speed_mm_s (100.0) (got 200.0)"),
]


@pytest.mark.parametrize(("text", "message"), BAD_CONFIGS)
def test_bad_config_names_file_section_and_field(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "printer.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    lines = str(info.value).splitlines()
    assert lines[0] == f"{path}: 1 error(s) in configuration"
    assert lines[1] == "  " + message


def test_every_bad_bound_is_named(tmp_path: Path) -> None:
    # One check over the box stopped at the first bad gain (found by review).
    path = tmp_path / "box.toml"
    path.write_text("[tuner.bounds]\nkp = [10, 5]\nkd = [0, 0]\nkdd = [-1, 3]\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).splitlines() == [
        f"{path}: 3 error(s) in configuration",
        "  [tuner.bounds] kp: need 0 <= low < high (got [10.0, 5.0])",
        "  [tuner.bounds] kd: need 0 <= low < high (got [0.0, 0.0])",
        "  [tuner.bounds] kdd: need 0 <= low < high (got [-1.0, 3.0])",
    ]


def test_every_error_is_reported_at_once(tmp_path: Path) -> None:
    path = tmp_path / "many.toml"
    path.write_text("[control]\nrate_hz = 1\nfoo = 2\n[window]\nduration_s = 0\n")
    with pytest.raises(ConfigError, match=r"3 error\(s\)"):
        load_config(path)


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("[control\n")
    with pytest.raises(ConfigError, match=r"broken.toml: not valid TOML: .*line 1"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"nope.toml: cannot read: No such file"):
        load_config(tmp_path / "nope.toml")


def test_a_binary_file_is_refused_with_a_clear_message(tmp_path: Path) -> None:
    path = tmp_path / "firmware.bin"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ConfigError, match=r"firmware.bin: not UTF-8 text"):
        load_config(path)


def test_a_huge_file_is_refused_unread_past_the_cap(tmp_path: Path) -> None:
    # A log or a device named by mistake: read only up to the cap, then refused.
    path = tmp_path / "journal.log"
    path.write_bytes(b"# x\n" * (300 * 1024))
    with pytest.raises(ConfigError, match=r"journal.log: over 1024 KiB: is it a config"):
        load_config(path)


def test_a_config_can_come_through_a_pipe(tmp_path: Path) -> None:
    # `fcpd check-config <(...)` and `--config /dev/stdin` read a pipe, not a file.
    read_end, write_end = os.pipe()
    os.write(write_end, b"[control]\nreference_n = 0.25\n")
    os.close(write_end)
    try:
        assert load_config(f"/proc/self/fd/{read_end}").control.reference_n == 0.25
    finally:
        os.close(read_end)


def test_gains_left_out_of_manual_gains_are_zero(tmp_path: Path) -> None:
    path = tmp_path / "g.toml"
    path.write_text("[tuner.manual_gains]\nkp = 20\nki = 30\n")
    g = load_config(path).tuner.manual_gains
    assert g is not None
    assert (g.kp, g.ki, g.kd, g.kdd) == (20.0, 30.0, 0.0, 0.0)


def test_command_line_overrides_are_validated() -> None:
    with pytest.raises(ConfigError, match=r"(?s)command line: .*\[control\] reference_n"):
        FcpdConfig().with_overrides({"control": {"reference_n": 9.0}})


def test_config_models_are_frozen() -> None:
    cfg = FcpdConfig()
    with pytest.raises(Exception, match="frozen"):
        cfg.control.rate_hz = 10.0  # type: ignore[misc]


def test_example_file_is_valid_toml_with_only_known_sections() -> None:
    raw = tomllib.loads((REPO / "configs" / "simulate.toml").read_text())
    assert set(raw) <= set(FcpdConfig.model_fields)


def test_a_nan_or_an_infinity_is_named_as_not_finite() -> None:
    # It used to be reported against the bound it happened to fail first ("less than or
    # equal to 600 (got nan)").
    for text in ("[tuner.relay]\nskip_s = nan\n", "[control]\nreference_n = inf\n",
                 "[links.sensor]\nurl = \"tcp://127.0.0.1:9\"\nconnect_timeout_s = nan\n",
                 # The PLC link's section lacked the setting until 2026-12-21 (a review).
                 "[links.plc]\nrequest_timeout_s = nan\n"):
        with pytest.raises(ConfigError, match="Input should be a finite number"):
            parse_config(text, "c.toml")


def test_the_service_template_serves_status_on_loopback_only() -> None:
    # The template the README installs turns the endpoint on for `fcpd rearm`; it has no
    # authentication, so it must stay on loopback.
    from fcpd.status import is_loopback

    cfg = load_config(REPO / "configs" / "emulated.toml")
    assert cfg.status.enabled and is_loopback(cfg.status.host)
    assert not load_default_config().status.enabled


def test_a_deadman_shorter_than_two_control_periods_is_refused(tmp_path: Path) -> None:
    # At 100 Hz one FEED goes out every 10 ms: the 5 ms default tripped the agent between
    # FEEDs and the service could never extrude.
    path = tmp_path / "c.toml"
    link = '[links.stepper]\nurl = "tcp://127.0.0.1:8766"\n'
    path.write_text("[control]\nrate_hz = 100.0\n" + link)
    with pytest.raises(ConfigError, match=r"deadman_ms: must span at least two control"
                       r" periods, 20 ms at \[control\] rate_hz = 100.*\(got 5\)"):
        load_config(path)
    path.write_text("[control]\nrate_hz = 100.0\n" + link + "deadman_ms = 50\n")
    stepper = load_config(path).links.stepper
    assert stepper is not None and stepper.deadman_ms == 50
    path.write_text(link)  # 1 kHz and 5 ms: 5 periods
    assert load_config(path).links.stepper is not None


def test_with_a_random_first_point_the_daemon_still_warms_up_on_gains_inside_the_box() -> None:
    # "random" was left out of the box check, and without manual gains it warmed up and
    # recovered on the paper's Kp = Ki = 50 (found by review).
    text = '[tuner]\ninitial = "random"\n[tuner.manual_gains]\nkp = 400.0\nki = 900.0\n'
    with pytest.raises(ConfigError) as info:
        parse_config(text, "c.toml")
    assert "[tuner] manual_gains: kp = 400.0 is outside bounds.kp [0.0, 50.0]" in str(info.value)
    cfg = parse_config('[tuner]\ninitial = "random"\n', "c.toml")
    assert cfg.tuner.first_gains() == cfg.tuner.relay.warmup_gains
    with pytest.raises(ConfigError, match=r"warmup_gains: kp = 5.0 is outside bounds.kp"
                                          r" \[10.0, 50.0\] \(initial = \"random\""):
        parse_config('[tuner]\ninitial = "random"\n[tuner.bounds]\nkp = [10.0, 50.0]\n',
                     "c.toml")
    # The Tuner on its own takes any box with a random first point (a harness's units).
    TunerConfig(initial="random", bounds=BoundsConfig(kp=(10.0, 50.0)))


def test_a_context_or_printer_text_the_trial_store_cannot_keep_is_refused() -> None:
    # "LCP\u0000" passed: the print ran, every window failed to be stored ("material:
    # contains a NUL character"), and the run still exited 0 (found by review).
    text = '[context]\nmaterial = "LCP\\u0000"\ngeometry = "tow\\u0000er"\n' \
           '[store]\nprinter_id = "p\\u0000"\n'
    with pytest.raises(ConfigError) as info:
        parse_config(text, "x.toml")
    message = str(info.value)
    assert "3 error(s)" in message
    for where in ("[context] material", "[context] geometry", "[store] printer_id"):
        assert f"{where}: contains a NUL character" in message
    assert parse_config('[context]\nmaterial = "PETG-CF"\n', "x.toml").context.material \
        == "PETG-CF"
