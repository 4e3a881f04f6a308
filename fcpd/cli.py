"""The ``fcpd`` command line."""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fcpd import __version__
from fcpd.config import (
    GEOMETRY_MAX_CHARS,
    ConfigError,
    FcpdConfig,
    load_config,
    load_default_config,
)

DESCRIPTION = """\
fcpd holds the extrusion force of a force-controlled FFF printer at a reference with a
four-gain PID, and tunes those gains while the part prints: every window (10 s) deploys one
controller, its force RMSE is its cost, and a Gaussian-process model with expected
improvement picks the next one.
"""

EPILOG = """\
commands:
  fcpd --simulate [options]   tune a simulated printer printing the tower (same as
                              `fcpd simulate`); no hardware needed
  fcpd run --config FILE      drive a printer (the systemd service); faults wait for
                              `fcpd rearm`
  fcpd emulate [--config F]   an emulated printer behind real links (sensor, Pi
                              stepper agent, PLC) for `fcpd run` to drive
  fcpd status | fcpd rearm    what a running fcpd is doing; re-arm it after a fault
  fcpd interlock show|clear   the restart interlock: after a fault not re-armed or an
                              unclean exit, fcpd run starts faulted; clear it offline
  fcpd check-config FILE      validate a config file and name every problem
  fcpd trials list|export|import|migrate
                              the trial store: every window of every print
  fcpd report RUN [--compare RUN2]
                              plots of a run: convergence, gains, force traces
                              (needs: pip install 'fcpd[report]')
  fcpd gcode tower|rounded-square
                              G-code of the sample parts, for --gcode

examples:
  fcpd --simulate                                  # embedded defaults: 0.3 N, 60 windows
  fcpd --simulate --reference 0.2 --windows 30 --seed 7
  fcpd --simulate --json | jq .reduction_pct
  fcpd --simulate --reference 0.2 && fcpd --simulate --reference 0.4 \
    && fcpd --simulate --reference 0.3 --transfer     # learn 0.3 N from 0.2 and 0.4 N
  fcpd check-config configs/simulate.toml
  fcpd --simulate --gcode examples/rounded-square.gcode   # your own part
  fcpd report RUN --compare OTHER_RUN              # e.g. with vs without --transfer
"""


# A latched safety fault ended the run (the extruder was stopped).
EXIT_FAULT = 3
# --simulate --inject: a fault injected to test the guard that the guard never latched (a
# check of the guard that fails must not read as a pass; exit 0 hid it in scripts and CI).
EXIT_INJECT_UNSEEN = 4


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        # (argparse's own message named this function: "invalid _positive_float value".)
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):  # nan: "must be > 0, got nan" misled
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        # (argparse's own message named this function: "invalid _positive_int value".)
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _add_store_options(parser: argparse.ArgumentParser, default: Any) -> None:
    """``--store`` or ``--config``: which trial store ``fcpd trials`` uses."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--store", metavar="PATH|URL", default=default,
                       help="SQLite file (default: $XDG_STATE_HOME/fcpd/trials.sqlite) or a"
                       " PostgreSQL URL, postgresql://user@host:port/db")
    where.add_argument("--config", metavar="FILE", default=default,
                       help="the store a daemon's config names ([store] url or path), e.g."
                       " /etc/fcpd/fcpd.toml")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fcpd", description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"fcpd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    sim = sub.add_parser(
        "simulate", help="tune a simulated printer (also: fcpd --simulate)",
        description="Run the real daemon (loop, tuner, records) against a simulated printer "
        "printing the tower, on virtual time unless --realtime.",
    )
    sim.add_argument("--config", metavar="FILE",
                     help="TOML config (default: the embedded configs/simulate.toml)")
    sim.add_argument("--reference", type=_positive_float, metavar="N",
                     help="reference force F_r in newtons (config: control.reference_n);"
                          " below [guard] hard_limit_n / soft_limit_factor, 0.71 N by"
                          " default")
    sim.add_argument("--windows", type=_positive_int, metavar="N",
                     help="number of tuning windows (config: sim.windows)")
    sim.add_argument("--seed", type=int, metavar="N", help="random seed (config: sim.seed)")
    sim.add_argument("--realtime", action="store_true",
                     help="run on the real clock, as on a printer (10 s per window)")
    sim.add_argument("--transfer", action="store_true",
                     help="warm-start from earlier prints in the trial store with the same"
                     " material, nozzle, geometry and temperature (any reference force)")
    sim.add_argument("--inject", action="append", default=[], metavar="KIND@S[+D]",
                     help="make the simulated hardware fail S seconds into the print (for D"
                     " > 0 seconds): dropout, frozen, plc or overrun; repeatable. One the"
                     " guard never latched is named in the summary (NOT SEEN) and exits 4")
    sim.add_argument("--json", action="store_true",
                     help="print the summary as one JSON object on stdout")
    sim.add_argument("--out", metavar="DIR",
                     help="parent folder for the run folder "
                     "(default: run.out_dir or $XDG_STATE_HOME/fcpd/runs)")
    sim.add_argument("--gcode", metavar="FILE",
                     help="print this G-code file instead of the tower (config:"
                     " sim.motion.gcode); it repeats if it ends before the windows do")
    sim.add_argument("--no-report", action="store_true",
                     help="do not draw the report at the end (fcpd report RUN draws it later)")

    rep = sub.add_parser(
        "report", help="plots of a run: convergence, gains explored, force traces",
        description="Draw a run's report into RUN/report/: index.html (self-contained, "
        "figures inlined) and one PNG per figure. Needs matplotlib: "
        "pip install 'fcpd[report]'.",
    )
    rep.add_argument("run", metavar="RUN", help="a run folder written by fcpd --simulate")
    rep.add_argument("--compare", metavar="RUN", action="append", default=[],
                     help="another run to overlay in the convergence plot (repeatable),"
                     " e.g. the same print with --transfer")
    rep.add_argument("--out", metavar="DIR", help="where to write (default: RUN/report)")

    gc = sub.add_parser("gcode", help="G-code of the sample parts, for --gcode",
                        description="Write the G-code of a sample part to stdout (or -o).")
    gc.add_argument("part", choices=["tower", "rounded-square"],
                    help="tower: the default tower of [sim.motion]; rounded-square: a"
                    " 30 mm square with rounded corners cut into short chords")
    gc.add_argument("--config", metavar="FILE", help="TOML config (default: embedded)")
    gc.add_argument("--layers", type=_positive_int, metavar="N",
                    help="number of layers (tower default: enough for sim.windows;"
                    " rounded-square: 40)")
    gc.add_argument("-o", "--output", metavar="FILE", help="file to write (default: stdout)")

    tr = sub.add_parser("trials", help="list, export or import stored trials",
                        description="The trial store: every window of every print.")
    _add_store_options(tr, default=None)
    trs = tr.add_subparsers(dest="trials_command", metavar="ACTION", required=True)
    tl = trs.add_parser("list", help="one line per trial, newest last")
    tl.add_argument("--material")
    tl.add_argument("--geometry")
    tl.add_argument("--print-id")
    tl.add_argument("--last", type=_positive_int, metavar="N", help="only the last N")
    te = trs.add_parser("export", help="write trials as CSV or JSON")
    te.add_argument("--format", choices=["csv", "json"], default="csv")
    te.add_argument("-o", "--output", metavar="FILE", help="file to write (default: stdout)")
    ti = trs.add_parser("import", help="add trials from a CSV or JSON export")
    ti.add_argument("file", metavar="FILE")
    tm = trs.add_parser("migrate", help="create the store, or bring it to this fcpd's"
                        " schema version (list and export only read)")
    for action in (tl, te, ti, tm):
        # Also after the action (`fcpd trials list --store X`); SUPPRESS keeps one given
        # before it (the sub-parser's values win, so an absent one must not be None).
        _add_store_options(action, default=argparse.SUPPRESS)

    run = sub.add_parser(
        "run", help="drive a printer: the service (systemd runs this)",
        description="Control and tune a real printer through [links] (or the simulated "
        "printer on the real clock with [run] hal = \"simulated\"), until SIGTERM. Faults "
        "stop the extruder and wait for `fcpd rearm`.")
    run.add_argument("--config", metavar="FILE",
                     help="TOML config (default: the embedded defaults, which have no links)")

    from fcpd.emulate.cli import add_emulate_command
    from fcpd.interlock_cli import add_interlock_command
    from fcpd.status_cli import add_status_commands

    add_emulate_command(sub)
    add_status_commands(sub)
    add_interlock_command(sub)

    chk = sub.add_parser("check-config", help="validate a config file",
                         description="Validate a TOML config; exit 0 if valid, 2 if not.")
    chk.add_argument("file", metavar="FILE")
    return parser


def config_folder(path: str) -> Path | None:
    """The folder a config file's relative paths are relative to: its own, for a file
    named by a path under /dev or /proc (``/dev/stdin`` redirected from a file) the real
    file's; None for a pipe, whose relative paths stay the working directory's."""
    p = Path(path)
    if p.is_absolute() and p.parts[1:2] in (("dev",), ("proc",)):
        p = p.resolve()  # /dev/stdin -> /proc/self/fd/0 -> the file, or pipe:[n]
    return p.parent if p.is_file() else None


def _simulate_config(args: argparse.Namespace) -> FcpdConfig:
    cfg = load_config(args.config) if args.config else load_default_config()
    overrides: dict[str, dict[str, Any]] = {"control": {}, "sim": {}}
    if args.reference is not None:
        overrides["control"]["reference_n"] = args.reference
    if args.windows is not None:
        overrides["sim"]["windows"] = args.windows
    if args.seed is not None:
        overrides["sim"]["seed"] = args.seed
    if args.realtime:
        overrides["sim"]["realtime"] = True
    from pathlib import Path

    if args.gcode is not None:
        motion = cfg.sim.motion.model_dump()
        # Resolved, so the run's config.toml names the file itself (not a symlink that
        # may point elsewhere later, nor a "..", under a folder that may go), except under
        # /dev and /proc: /dev/stdin (a pipe, <(...)) resolved to /proc/PID/fd/pipe:[N],
        # which cannot be opened (a review, 2026-12-21).
        given = Path(args.gcode).absolute()
        special = given.parts[1:2] in (("dev",), ("proc",))
        motion["gcode"] = str(given if special else given.resolve())
        overrides["sim"]["motion"] = motion
    elif (args.config and cfg.sim.motion.gcode and not Path(cfg.sim.motion.gcode).is_absolute()
          and (folder := config_folder(args.config)) is not None):
        # Relative to the config file, as the file is read wherever fcpd runs, and written
        # out whole: the run folder's config.toml, passed back with --config from another
        # directory, named a file that was not there (or, worse, another one that was). A
        # config through a pipe (--config <(...), /dev/stdin) has no folder: the working
        # directory, as before.
        motion = cfg.sim.motion.model_dump()
        motion["gcode"] = str((folder / motion["gcode"]).resolve())
        overrides["sim"]["motion"] = motion
    if cfg.with_overrides(overrides).sim.motion.gcode and cfg.context.geometry == "tower":
        # Trials of a G-code part must not be mixed with the tower's in transfer learning.
        gcode = args.gcode or cfg.sim.motion.gcode
        overrides["context"] = {"geometry": gcode_geometry(Path(gcode).stem)}
    return cfg.with_overrides(overrides)


def gcode_geometry(stem: str) -> str:
    """The ``[context] geometry`` of a G-code part: ``gcode:<file stem>``, a long stem cut
    to fit the field's 100 characters with a hash of the whole, so two long names stay
    two contexts (a 120-character file name failed the print with an error about
    ``[context] geometry``, which the user never set: a review, 2026-12-21)."""
    label = f"gcode:{stem}"
    if len(label) <= GEOMETRY_MAX_CHARS:
        return label
    digest = hashlib.sha256(stem.encode("utf-8", "surrogatepass")).hexdigest()[:10]
    return f"{label[:GEOMETRY_MAX_CHARS - 11]}~{digest}"


def _simulate(args: argparse.Namespace) -> int:  # noqa: PLR0911 - one exit code per outcome
    from fcpd.daemon import TaskCrashError
    from fcpd.gcode import GcodeError
    from fcpd.hal.sim.faults import FaultSpecError, InjectedFault
    from fcpd.logs import configure_logging
    from fcpd.runfolder import RunFolderCreateError
    from fcpd.simulate import StartInterruptedError, run_simulation
    from fcpd.tuner.store import StoreError

    try:
        cfg = _simulate_config(args)
        inject = [InjectedFault.parse(x) for x in args.inject]
    except (ConfigError, FaultSpecError) as exc:
        print(exc, file=sys.stderr)
        return 2
    configure_logging(cfg.log)
    try:
        summary = run_simulation(cfg, args.out, args.json, args.transfer, inject,
                                 report=not args.no_report)
    except (GcodeError, StoreError, RunFolderCreateError) as exc:
        # Setup errors: nothing was printed yet (fcpd run exits 5 for the store and the
        # run folder; here they are bad input, like the config's).
        what = ("bad G-code: " if isinstance(exc, GcodeError) else
                "cannot open the trial store: " if isinstance(exc, StoreError) else "")
        if "cannot open the trial store" in str(exc):
            what = ""  # the store's own message says it (it was said twice)
        print(f"fcpd: {what}{exc}", file=sys.stderr)
        return 2
    except TaskCrashError as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 1
    except StartInterruptedError:
        # Ctrl-C (or SIGTERM) during the start, before the print's own handlers (which
        # stop it cleanly and keep the summary) are in place: the start cleans up after
        # itself (a traceback, and a run folder with its config only, until 2026-12-21).
        print("fcpd: interrupted before the print started; it left no run folder",
              file=sys.stderr)
        return 130
    if summary["faults"]:
        return EXIT_FAULT
    # 130: the shell's code for "stopped by Ctrl-C"; what was done is kept.
    if (summary["interrupted"] or summary.get("report_interrupted")
            or summary.get("output_interrupted")):
        return 130
    return EXIT_INJECT_UNSEEN if summary.get("inject_unseen") else 0


def _run(args: argparse.Namespace) -> int:
    import signal
    import threading

    # Until the service's own handler is in place (after the imports and the config): a
    # SIGHUP (logrotate, a script) in the first seconds killed the process, and systemd
    # counted the failure. One that comes while fcpd starts is remembered, and the service
    # re-reads the config once the daemon runs (the file may have changed after it was read).
    hup = threading.Event()
    signal.signal(signal.SIGHUP, lambda _signum, _frame: hup.set())
    from pathlib import Path

    from fcpd.logs import configure_logging
    from fcpd.service import run_service

    try:
        cfg = load_config(args.config) if args.config else load_default_config()
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    configure_logging(cfg.log)
    return run_service(cfg, Path(args.config) if args.config else None, hup)


def _report(args: argparse.Namespace) -> int:
    from fcpd.report import ReportUnavailableError, require_matplotlib
    from fcpd.report.run import RunFolderError, load_run

    try:
        # The folders first: a path that is no run is exit 2, with or without matplotlib
        # (without it, a mistyped path was answered "install matplotlib", exit 3).
        for run in [args.run, *(args.compare or [])]:
            load_run(run)
    except RunFolderError as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 2
    try:
        require_matplotlib()
    except ReportUnavailableError as exc:
        print(exc, file=sys.stderr)
        return 3
    from fcpd.report.render import ReportWriteError, render_report

    try:
        report = render_report(args.run, args.compare, args.out)
    except (RunFolderError, ReportWriteError) as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 2
    for note in report.notes:
        print(f"fcpd: note: {note}", file=sys.stderr)
    print(report.html_path)
    return 0


def _gcode(args: argparse.Namespace) -> int:
    from fcpd.gcode.generate import rounded_square_gcode, tower_gcode

    try:
        cfg = load_config(args.config) if args.config else load_default_config()
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.part == "tower":
        lines = tower_gcode(cfg, args.layers)
    else:
        lines = rounded_square_gcode(cfg, layers=args.layers or 40)
    text = "\n".join(lines) + "\n"
    if args.output:
        from pathlib import Path

        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as exc:  # a file where a folder should be, no permission
            # As fcpd trials export -o says it.
            print(f"{args.output}: cannot write: {exc.strerror or exc}", file=sys.stderr)
            return 2
    else:
        sys.stdout.write(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fcpd`` console script."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    # `fcpd --simulate ...` is the documented spelling; it is the `simulate` command.
    if "--simulate" in args_in:
        args_in.remove("--simulate")
        args_in.insert(0, "simulate")
    parser = build_parser()
    args = parser.parse_args(args_in)

    if args.command == "check-config":
        try:
            checked = load_config(args.file)
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            return 2
        print(f"{args.file}: OK")
        # Valid for fcpd --simulate, but fcpd run would stop at start-up (it said OK, and
        # fcpd run exited 4 on a config without links).
        links = checked.links
        if checked.run.hal == "links" and (links.sensor is None or links.stepper is None):
            missing = [n for n, v in (("sensor", links.sensor), ("stepper", links.stepper))
                       if v is None]
            print(f"{args.file}: note: fcpd run would refuse it: [run] hal = \"links\""
                  f" needs {' and '.join(f'[links.{m}]' for m in missing)} (fcpd --simulate"
                  " does not)", file=sys.stderr)
        mismatch = checked.sensor_rate_mismatch()
        if checked.run.hal == "links" and mismatch is not None:
            # Config alone decides it, so it is said here, not first at start-up (found by
            # review: check-config said OK, and fcpd run exited 4).
            print(f"{args.file}: note: fcpd run would refuse it: {mismatch}",
                  file=sys.stderr)
        for advice in checked.advisories():
            print(f"{args.file}: note: {advice}", file=sys.stderr)
        if checked.sim.motion.gcode:
            from pathlib import Path

            print(f"{args.file}: note: [sim.motion] gcode is read by fcpd --simulate only",
                  file=sys.stderr)
            gcode = Path(checked.sim.motion.gcode)  # as --simulate reads it
            if (folder := config_folder(args.file)) is not None:
                gcode = folder / gcode
            if not gcode.is_file():
                print(f"{args.file}: note: [sim.motion] gcode {str(gcode)!r} does not exist",
                      file=sys.stderr)
        return 0

    if args.command == "trials":
        from fcpd.trials_cli import run_trials

        if args.store and args.config:  # one before the action and one after it
            parser.error("trials: argument --store: not allowed with argument --config")

        return run_trials(args)

    from fcpd.emulate.cli import run_emulate
    from fcpd.interlock_cli import run_interlock

    if args.command in ("status", "rearm"):
        from fcpd.status_cli import run_status_command

        return run_status_command(args)
    commands = {"report": _report, "gcode": _gcode, "simulate": _simulate, "run": _run,
                "emulate": run_emulate, "interlock": run_interlock}
    if args.command in commands:
        return commands[args.command](args)

    parser.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
