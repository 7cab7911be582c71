"""The console's widgets: each one shows one part of the operator's picture and nothing else.

Widgets are passive: they render what they are given (``show(...)``) and never talk to the
session or the bus, so the screens decide *when* to refresh and a test (or the snapshot) can put
any widget in a known state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rich.console import Group
from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.widget import Widget
from textual.widgets import DataTable, ProgressBar, Static
from textual_plotext import PlotextPlot

from dbc.lap_contract import FAIL_E_PSI, FAIL_E_Y
from dbc.theta import THETA_TABLE, to_physical
from tuner.session_records import Trial


def _fmt(value: float | None, spec: str = ".4f", none: str = "–") -> str:
    return none if value is None or not math.isfinite(value) else format(value, spec)


# ---------------------------------------------------------------------------------- proposal


class ProposalPanel(Static):
    """The trial to drive next: θ normalised and physical, and what the model predicted."""

    def show(self, trial: Trial | None) -> None:
        if trial is None:
            self.update(Text("No trial open. Press n for the next proposal or b for a baseline.",
                             style="dim"))
            return
        table = Table(box=None, pad_edge=False, expand=True, header_style="bold")
        for col, justify in (("θ", "left"), ("name", "left"), ("norm.", "right"),
                             ("physical", "right"), ("unit", "left")):
            table.add_column(col, justify=justify)  # type: ignore[arg-type]
        phys = to_physical(np.asarray(trial.theta))
        for i, (spec, t, p) in enumerate(zip(THETA_TABLE, trial.theta, phys)):
            table.add_row(f"θ{i + 1}", spec.name, f"{t:.4f}", f"{p:.5g}", spec.unit)
        title = Text.assemble(
            (f"Trial {trial.number}", "bold"), f"  {trial.kind}  ", (trial.status, "italic")
        )
        if trial.kind == "proposal":
            pred = Text.assemble(
                "predicted J ", (f"{_fmt(trial.pred_mean)} ± {_fmt(trial.pred_std)}", "bold"),
                *p_complete_parts(trial),
                f"   acq {_fmt(trial.acq_value, '.3g')}   ρ {_fmt(trial.rho, '.3f')}"
                f"   ({trial.model_kind or '?'})",
            )
        else:
            pred = Text("baseline: evaluated, never proposed by the model", style="dim")
        self.update(Group(title, table, pred))


# ---------------------------------------------------------------------------------- ECU


class EcuPanel(Static):
    """What the ECU runs now and where the write / lap handshake stands."""

    def show(self, *, ecu_set: str, ack: str, lap_state: str) -> None:
        table = Table.grid(padding=(0, 1))
        table.add_column(style="bold")
        table.add_column()
        table.add_row("on ECU", ecu_set)
        table.add_row("write", ack)
        table.add_row("lap", lap_state)
        self.update(table)


# ---------------------------------------------------------------------------------- live lap


@dataclass
class LapPicture:
    """What the live lap view shows, computed from the samples received so far."""

    t: np.ndarray
    e_y: np.ndarray
    e_psi: np.ndarray
    delta: np.ndarray
    progress: float  # % of the lap
    speed: float  # m/s
    max_abs_e_y: float
    running_cost: float | None  # J over the samples so far (None below 3 samples)

    @property
    def margin(self) -> float:
        """How far the worst |e_y| so far is from its deviation limit (m); the e_ψ plot shows
        the heading limit."""
        return FAIL_E_Y - self.max_abs_e_y


#: Braille dot bits by (row within a cell 0..3, column within a cell 0..1).
_BRAILLE_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.int32)
_LABEL_WIDTH = 8


def braille_lines(t: np.ndarray, y: np.ndarray, width: int, height: int,
                  y_range: tuple[float, float], levels: Sequence[float] = ()) -> list[str]:
    """A line plot as ``height`` strings of ``width`` braille characters (2×4 dots per cell).

    Each dot column shows the min…max of the samples that fall into it, so a 3600-sample lap
    keeps its spikes on 80 columns; ``levels`` are drawn as dotted horizontal lines. numpy
    only: this is drawn several times a second on the UI loop, and must cost well under a ms.
    """
    cols, rows = 2 * width, 4 * height
    dots = np.zeros((rows, cols), dtype=bool)
    lo, hi = y_range
    span = hi - lo if hi > lo else 1.0

    def row_of(v: np.ndarray) -> np.ndarray:
        return np.clip(np.rint((hi - v) / span * (rows - 1)), 0, rows - 1).astype(int)

    for level in levels:
        if lo <= level <= hi:
            dots[row_of(np.array([level]))[0], ::3] = True
    if t.size:
        t0, t1 = float(t[0]), float(t[-1])
        cx = np.zeros(t.size, dtype=int) if t1 <= t0 else np.clip(
            ((t - t0) / (t1 - t0) * (cols - 1)).astype(int), 0, cols - 1)
        starts = np.flatnonzero(np.r_[True, cx[1:] != cx[:-1]])
        used = cx[starts]
        top = row_of(np.maximum.reduceat(y, starts))
        bottom = row_of(np.minimum.reduceat(y, starts))
        # join each column to the previous one so the line has no gaps
        prev_top, prev_bottom = np.r_[top[:1], top[:-1]], np.r_[bottom[:1], bottom[:-1]]
        r0 = np.minimum(top, prev_bottom)
        r1 = np.maximum(bottom, prev_top)
        r = np.arange(rows)[:, None]
        dots[:, used] |= (r >= np.minimum(r0, top)) & (r <= np.maximum(r1, bottom))
    cells = dots.reshape(height, 4, width, 2)
    codes = 0x2800 + np.einsum("hrwc,rc->hw", cells.astype(np.int32), _BRAILLE_BITS)
    return ["".join(map(chr, row)) for row in codes]


class TracePlot(Widget):
    """One live trace against lap time (braille line plot), with optional ± limit lines."""

    DEFAULT_CSS = "TracePlot { height: 1fr; }"

    def __init__(self, title: str, unit: str, limit: float | None = None, **kw) -> None:
        super().__init__(**kw)
        self._title, self._unit, self._limit = title, unit, limit
        self._t = self._y = np.zeros(0)

    def show(self, t: np.ndarray, y: np.ndarray) -> None:
        self._t, self._y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
        self.refresh()

    def _range(self) -> tuple[float, float]:
        peak = float(np.max(np.abs(self._y))) if self._y.size else 0.0
        if self._limit is not None and peak > 0.75 * self._limit:
            peak = max(peak, self._limit)  # close to the limit: show the limit lines
        peak = peak * 1.1 if peak > 0 else 1.0
        return -peak, peak

    def render(self) -> Text:
        width = max(self.size.width - _LABEL_WIDTH, 4)
        height = max(self.size.height - 2, 1)
        lo, hi = self._range()
        levels = [0.0] + ([self._limit, -self._limit] if self._limit is not None else [])
        lines = braille_lines(self._t, self._y, width, height, (lo, hi), levels)
        now = f"{self._y[-1]:+.4g}" if self._y.size else "–"
        out = Text.assemble((f"{self._title} [{self._unit}]", "bold"), f"  now {now}\n")
        for i, line in enumerate(lines):
            label = f"{hi:+.3g}" if i == 0 else f"{lo:+.3g}" if i == height - 1 else ""
            out.append(f"{label:>{_LABEL_WIDTH - 1}} ", style="dim")
            out.append(line + "\n", style="cyan")
        t_end = f"{self._t[-1]:.1f} s" if self._t.size else ""
        out.append(f"{'':>{_LABEL_WIDTH}}0 s{t_end:>{max(width - 3, 0)}}", style="dim")
        return out


class LapView(Vertical):
    """The lap in progress: progress along the track, e_y / e_ψ / δ, margin, running cost."""

    def compose(self) -> ComposeResult:
        with Horizontal(id="lap-head"):
            yield ProgressBar(total=100.0, show_eta=False, id="lap-progress")
            yield Static(id="lap-metrics")
        with Horizontal(id="lap-plots"):
            yield TracePlot("e_y", "m", limit=FAIL_E_Y, id="plot-ey")
            yield TracePlot("e_ψ", "rad", limit=FAIL_E_PSI, id="plot-epsi")
            yield TracePlot("δ", "rad", id="plot-delta")

    def show(self, pic: LapPicture | None, headline: str = "") -> None:
        bar = self.query_one("#lap-progress", ProgressBar)
        metrics = self.query_one("#lap-metrics", Static)
        empty = np.zeros(0)
        if pic is None:
            bar.update(progress=0.0)
            metrics.update(Text(headline or "no lap yet", style="dim"))
            for pid in ("#plot-ey", "#plot-epsi", "#plot-delta"):
                self.query_one(pid, TracePlot).show(empty, empty)
            return
        bar.update(progress=pic.progress)
        margin_style = "bold red" if pic.margin < 0.5 else "bold yellow" if pic.margin < 1.0 else "bold green"
        metrics.update(Text.assemble(
            (headline + "  " if headline else ""),
            f"{pic.progress:5.1f} %  v {pic.speed:5.1f} m/s  ",
            "|e_y| max ", (f"{pic.max_abs_e_y:.3f} m", "bold"),
            "  margin ", (f"{pic.margin:+.3f} m", margin_style),
            "  J so far ", (_fmt(pic.running_cost), "bold"),
        ))
        self.query_one("#plot-ey", TracePlot).show(pic.t, pic.e_y)
        self.query_one("#plot-epsi", TracePlot).show(pic.t, pic.e_psi)
        self.query_one("#plot-delta", TracePlot).show(pic.t, pic.delta)


# ---------------------------------------------------------------------------------- history


HISTORY_COLUMNS = ("#", "kind", "status", "J", "lap s", "predicted", "P(complete)", "note")


def p_complete_parts(trial: Trial) -> tuple:
    """``   P(complete) 0.93`` for a failure-aware proposal (red below one half), else nothing."""
    if trial.p_complete is None:
        return ()
    style = "bold red" if trial.p_complete < 0.5 else "bold"
    return ("   P(complete) ", (f"{trial.p_complete:.2f}", style))


def p_complete_cell(t: Trial) -> Text:
    """The prediction next to what the lap did: ``0.93 ✓`` / ``0.93 ✗`` (✗ in red)."""
    if t.p_complete is None:
        return Text("")
    outcome = {"completed": ("✓", "green"), "failed": ("✗", "bold red")}.get(t.status)
    if outcome is None:
        return Text(f"{t.p_complete:.2f}")
    return Text.assemble(f"{t.p_complete:.2f} ", outcome)


class HistoryTable(DataTable):
    """Every trial of the session, newest last."""

    def on_mount(self) -> None:
        self.cursor_type = "row"
        self.zebra_stripes = True
        self.add_columns(*HISTORY_COLUMNS)

    def show(self, trials: Sequence[Trial], best_number: int | None) -> None:
        self.clear()
        for t in trials:
            status = Text(t.status, style={"completed": "green", "failed": "red",
                                           "interrupted": "yellow", "running": "bold cyan",
                                           "abandoned": "dim", "invalid": "magenta"}.get(t.status, ""))
            number = Text(f"{t.number}{' ★' if t.number == best_number else ''}")
            pred = "" if t.pred_mean is None else f"{t.pred_mean:.4f}±{_fmt(t.pred_std, '.3f')}"
            self.add_row(number, t.kind, status, _fmt(t.cost, ".4f", ""),
                         _fmt(t.lap_time, ".2f", ""), pred, p_complete_cell(t), t.note or "",
                         key=str(t.number))
        if trials:
            self.move_cursor(row=len(trials) - 1)


class CostPlot(PlotextPlot):
    """Cost per real-car query with the manual and best-from-simulation lines (paper, Fig. 9)."""

    def show(self, trials: Sequence[Trial]) -> None:
        plt = self.plt
        plt.clear_data()
        plt.clear_figure()
        plt.title("J per query")
        plt.xlabel("query")
        queries = [t for t in trials if t.kind == "proposal"]
        xs, ys, best, best_y = [], [], [], math.inf
        for i, t in enumerate(queries, start=1):
            y = t.model_cost
            if y is None:
                continue
            xs.append(i)
            ys.append(y)
            best_y = min(best_y, y)
            best.append(best_y)
        if xs:
            plt.scatter(xs, ys, marker="●", label="query")
            plt.plot(xs, best, color="green", label="best so far")
        for kind, colour, label in (("baseline-manual", "orange", "manual"),
                                    ("baseline-sim", "cyan", "best sim")):
            done = [t.cost for t in trials if t.kind == kind and t.status == "completed"]
            if done:
                plt.hline(min(done), colour)
                plt.text(label, x=1, y=min(done), color=colour)
        if not xs:
            plt.xlim(0, 5)
        self.refresh()


class StatusBar(Static):
    """Interface and channel, ECU heartbeat, frame rates, errors, the log file: one line."""

    def show(self, text: str | Text) -> None:
        self.update(text)
