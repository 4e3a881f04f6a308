"""The report's figures, drawn with matplotlib's object API on the Agg canvas.

No pyplot: figures are plain ``Figure`` objects with an Agg canvas, so nothing ever opens a
window or depends on a display, and each figure is freed when dropped.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from fcpd.report.run import RunData

GAIN_LABELS = {
    "kp": "Kp [(mm³/s)/N]",
    "ki": "Ki [(mm³/s)/(N·s)]",
    "kd": "Kd [(mm³/s)/(N/ms)]",
    "kdd": "Kdd [(mm³/s)/(N/ms)]",
}
# Half a layer of the default tower (1.4 s): one side and a corner, with the oscillation
# of a poor controller still readable.
ZOOM_S = 0.6


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def convergence_figure(runs: Sequence[RunData]) -> Figure:
    """Cost per window (markers) and best so far (steps), one colour per run (Fig. 4)."""
    fig = _figure(8.0, 4.5)
    ax = fig.add_subplot()
    for k, run in enumerate(runs):
        color = f"C{k}"
        idx, cost = run.costs()
        if not len(cost):
            continue
        ax.plot(idx, cost, "o", ms=3.5, alpha=0.45, color=color,
                label=f"cost per window — {run.label}")
        ax.step(idx, run.best_so_far(), where="post", lw=2.0, color=color,
                label=f"best so far — {run.label}")
        best = run.best_window
        rec = run.window(best) if best is not None else None
        if best is not None and rec is not None and rec.get("rmse_n") is not None:
            ax.plot([best], [rec["rmse_n"]], "*", ms=13, color=color, mec="black",
                    label=f"model's best controller (window {best})")
    ax.set_yscale("log")
    ax.set_xlabel("window")
    ax.set_ylabel("force RMSE [N]")
    ax.set_title("Convergence: cost per window and best so far")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # a run with no scored window has none
        ax.legend(fontsize=7, loc="upper right")
    return fig


def gains_figure(run: RunData) -> Figure:
    """Each gain against the window it was deployed in, coloured by the window's RMSE."""
    fig = _figure(10.0, 6.0)
    axes = fig.subplots(2, 2, sharex=True)
    ok = run.scored
    idx = np.array([w["index"] for w in ok], dtype=int)
    cost = np.array([w["rmse_n"] for w in ok], dtype=float)
    norm = LogNorm(vmin=float(cost.min()), vmax=float(cost.max())) if len(cost) and (
        cost.min() > 0 and cost.max() > cost.min()) else None
    best = run.best_window
    mappable = None
    for ax, name in zip(axes.flat, GAIN_LABELS, strict=True):
        values = np.array([w["gains"][name] for w in ok], dtype=float)
        mappable = ax.scatter(idx, values, c=cost, cmap="viridis_r", norm=norm, s=22)
        rec = run.window(best) if best is not None else None
        if rec is not None:
            ax.scatter([best], [rec["gains"][name]], s=150, facecolors="none",
                       edgecolors="red", linewidths=1.5, label=f"best (window {best})")
        ax.set_ylabel(GAIN_LABELS[name])
        ax.set_xlabel("window")
        ax.grid(True, alpha=0.3)
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=7, loc="best")
    if mappable is not None:
        fig.colorbar(mappable, ax=list(axes.flat), label="force RMSE [N]")
    fig.suptitle(f"Gains explored — {run.name}")
    return fig


def _trace_axes(ax: Axes, run: RunData, index: int, role: str, zoom: Axes) -> None:
    tr = run.trace(index)
    rec = run.window(index)
    if tr is None or rec is None:
        ax.text(0.5, 0.5, f"no trace recorded for window {index}", ha="center",
                transform=ax.transAxes)
        ax.set_xlabel("time in window [s]")
        ax.set_ylabel("force [N]")
        return
    t0 = float(rec["t_start_s"])
    t = tr["t_s"] - t0
    g = rec["gains"]
    rmse = rec.get("rmse_n")
    settle = float(rec.get("settle_s", 0.0))
    for a, span in ((ax, None), (zoom, (settle, settle + ZOOM_S))):
        sel = (t >= 0) if span is None else (t >= span[0]) & (t <= span[1])
        a.plot(t[sel], tr["force_n"][sel], lw=0.8, color="C0", label="force")
        a.plot(t[sel], tr["reference_n"][sel], lw=1.2, ls="--", color="black",
               label="reference")
        a.axvspan(0.0, settle, color="grey", alpha=0.15, lw=0,
                  label="settling (not scored)")
        a.set_xlabel("time in window [s]")
        a.set_ylabel("force [N]")
        a.grid(True, alpha=0.3)
        speed_ax = a.twinx()
        speed_ax.plot(t[sel], tr["head_speed_mm_s"][sel], lw=0.8, color="C1", alpha=0.7,
                      label="head speed")
        speed_ax.set_ylabel("head speed [mm/s]")
        if span is not None:
            a.set_xlim(*span)
        else:
            a.set_xlim(0.0, float(rec["t_end_s"]) - t0)
    rmse_text = f"RMSE {rmse:.4f} N" if rmse is not None else "not scored"
    ax.set_title(f"{role}: window {index}, Kp={g['kp']:.2f} Ki={g['ki']:.2f} "
                 f"Kd={g['kd']:.2f} Kdd={g['kdd']:.2f}, {rmse_text}", fontsize=9)
    zoom.set_title(f"zoom: {ZOOM_S:g} s after settling", fontsize=9)


def trace_figure(run: RunData) -> Figure:
    """Force, reference and head speed of the initial and the best controller, as recorded
    during the run (at the trace's 200 Hz), each with a zoom on the first layer after
    settling."""
    fig = _figure(13.0, 7.0)
    grid = fig.add_gridspec(2, 2, width_ratios=[3, 1])
    rows = [("initial controller", run.initial_window), ("best controller", run.best_window)]
    for r, (role, index) in enumerate(rows):
        ax, zoom = fig.add_subplot(grid[r, 0]), fig.add_subplot(grid[r, 1])
        if index is None:
            ax.text(0.5, 0.5, "no scored window", ha="center", transform=ax.transAxes)
            continue
        _trace_axes(ax, run, index, role, zoom)
    fig.suptitle(f"Force traces — {run.name}")
    handles, labels = [], []
    for a in fig.axes:
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(handles), fontsize=8)
    return fig
