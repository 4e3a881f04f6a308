"""Draw a run's report: PNGs and one self-contained HTML page (PNGs inlined as base64)."""

from __future__ import annotations

import base64
import html
import io
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.figure import Figure

from fcpd.report import require_matplotlib
from fcpd.report.run import RunData, load_run
from fcpd.trace import TRACE_RATE_HZ

# PNG resolution: sharp on a laptop screen, ~100-200 kB per figure.
DPI = 110


class ReportWriteError(Exception):
    """The report's folder or files cannot be written (a file where the folder should be,
    no permission); the message names the path and the reason."""


@dataclass
class Report:
    """What was written, and the figures (kept for tests and callers that want them)."""

    html_path: Path
    png_paths: dict[str, Path]
    figures: dict[str, Figure] = field(repr=False)
    render_s: float = 0.0
    # What the reader should know about the runs drawn (a last record cut short).
    notes: list[str] = field(default_factory=list)


def _summary_rows(run: RunData) -> list[tuple[str, str]]:
    s = run.summary
    rows: list[tuple[str, str]] = []

    def num(key: str, fmt: str, unit: str = "") -> str:
        v = s.get(key)
        return "—" if v is None else f"{v:{fmt}}{unit}"

    rows.append(("Reference force", num("reference_n", ".3f", " N")))
    rows.append(("Initial controller RMSE", num("initial_rmse_n", ".4f", " N")))
    best_w = s.get("best_window")
    rows.append(("Best controller RMSE", num("best_rmse_n", ".4f", " N")
                 + (f" (window {best_w}, model predicts "
                    f"{num('best_predicted_rmse_n', '.4f', ' N')})" if best_w else "")))
    rows.append(("Reduction", num("reduction_pct", ".1f", " %")))
    bg = s.get("best_gains")
    if bg:
        rows.append(("Best gains", " ".join(f"{k.capitalize()}={v:.3f}" for k, v in bg.items())))
    rows.append(("Windows", f"{len(run.scored)} scored of {len(run.windows)} recorded"))
    rows.append(("Seed", num("seed", "")))
    if s.get("transfer_prior_trials"):
        rows.append(("Transfer", f"{s['transfer_prior_trials']} earlier trials"))
    if s.get("gcode"):
        rows.append(("G-code", str(s["gcode"])))
    rows.append(("fcpd", str(s.get("fcpd_version", "—"))))
    return rows


def incomplete_notes(runs: Sequence[RunData]) -> list[str]:
    """One note per run whose windows.jsonl ends in a record cut short, or holds fewer
    scored windows than its summary counted (an emptied or truncated file: the figures
    then show less than the summary table)."""
    notes = [f"the last record of {r.path / 'windows.jsonl'} (line {r.incomplete_line}) is"
             " incomplete (the run was killed while writing it, or the disk was full);"
             " it is left out"
             for r in runs if r.incomplete_line is not None]
    for r in runs:
        counted = r.summary.get("windows")
        if isinstance(counted, int) and not isinstance(counted, bool) \
                and counted > len(r.scored):
            notes.append(f"{r.path / 'windows.jsonl'} holds {len(r.scored)} scored"
                         f" window(s) where the run's summary counted {counted}: the"
                         " figures show only those the file holds")
    return notes


def _page(run: RunData, others: Sequence[RunData], pngs: dict[str, bytes],
          captions: dict[str, str]) -> str:
    esc = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>fcpd report — {esc(run.name)}</title>",
        "<style>body{font-family:system-ui,sans-serif;max-width:1400px;margin:2em auto;"
        "padding:0 1em;color:#222}table{border-collapse:collapse}td{padding:2px 12px 2px 0}"
        "td:first-child{color:#555}img{max-width:100%;border:1px solid #ddd}"
        "figcaption{color:#555;font-size:90%;margin-bottom:2em}</style>",
        "</head><body>",
        f"<h1>fcpd report — {esc(run.name)}</h1>",
        f"<p>Run folder: <code>{esc(str(run.path))}</code></p>",
        "<table>",
    ]
    parts += [f"<tr><td>{esc(k)}</td><td>{esc(v)}</td></tr>" for k, v in _summary_rows(run)]
    parts.append("</table>")
    if others:
        parts.append("<p>Compared with: " + ", ".join(
            f"<code>{esc(o.label)}</code>" for o in others) + "</p>")
    for note in [*run.summary.get("notes", []), *incomplete_notes([run, *others])]:
        parts.append(f"<p><b>Note:</b> {esc(str(note))}</p>")
    for name, png in pngs.items():
        b64 = base64.b64encode(png).decode("ascii")
        parts.append(f'<figure><img alt="{esc(name)}" src="data:image/png;base64,{b64}">'
                     f"<figcaption>{esc(captions[name])} ({esc(name)}.png)</figcaption>"
                     "</figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


CAPTIONS = {
    "convergence": "Force RMSE of every window (dots) and the lowest so far (steps); the "
                   "star is the controller the GP model believes best.",
    "gains": "The four gains deployed in each window, coloured by that window's RMSE; "
             "the red ring is the best controller.",
    "traces": "Measured force, reference and head speed recorded during the run "
              f"({TRACE_RATE_HZ:g} Hz) "
              "for the first and the best controller; grey: the settling second, not "
              "scored.",
}


def render_report(run_dir: str | Path, compare: Sequence[str | Path] = (),
                  out_dir: str | Path | None = None) -> Report:
    """Draw the report of ``run_dir`` (compared with ``compare`` in the convergence plot)
    into ``out_dir`` (default ``run_dir/report``). Blocking; raises
    :class:`fcpd.report.ReportUnavailableError` without matplotlib and
    :class:`fcpd.report.run.RunFolderError` for a folder that is not a run and
    :class:`ReportWriteError` for an ``out_dir`` that cannot be written."""
    require_matplotlib()
    from fcpd.report.figures import convergence_figure, gains_figure, trace_figure

    started = time.perf_counter()
    run = load_run(run_dir)
    others = [load_run(p) for p in compare]
    out = Path(out_dir) if out_dir is not None else run.path / "report"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        # FileExistsError when a file of that name is there: its "File exists" misleads.
        why = "a file is in the way" if out.exists() else (exc.strerror or str(exc))
        raise ReportWriteError(f"{out}: cannot make the report folder: {why}") from exc
    figures = {
        "convergence": convergence_figure([run, *others]),
        "gains": gains_figure(run),
        "traces": trace_figure(run),
    }
    pngs: dict[str, bytes] = {}
    paths: dict[str, Path] = {}
    for name, fig in figures.items():
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI)
        pngs[name] = buf.getvalue()
        paths[name] = out / f"{name}.png"
    page = _page(run, others, pngs, CAPTIONS)
    html_path = out / "index.html"
    tmp = html_path.with_suffix(".tmp")
    try:
        for name, path in paths.items():
            path.write_bytes(pngs[name])
        tmp.write_text(page, encoding="utf-8")
        tmp.replace(html_path)
    except OSError as exc:  # a read-only folder, a full disk
        raise ReportWriteError(f"{exc.filename or out}: cannot write the report:"
                               f" {exc.strerror or exc}") from exc
    return Report(html_path, paths, figures, time.perf_counter() - started,
                  incomplete_notes([run, *others]))
