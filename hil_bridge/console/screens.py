"""The console's screens: session setup, stage 1, the stage-2 main view, and the small dialogs.

Screens lay widgets out and collect the operator's input; the decisions (what a key does in
which state, talking to the session and the ECU) live in :mod:`hil_bridge.console.app`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np
from rich.table import Table
from rich.text import Text
from textual import on
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Footer, Header, Input, Label, ProgressBar, Static
from textual_plotext import PlotextPlot

from dbc.theta import THETA_TABLE, to_physical
from hil_bridge.console.widgets import (
    CostPlot,
    EcuPanel,
    HistoryTable,
    LapView,
    ProposalPanel,
    StatusBar,
)

# ---------------------------------------------------------------------------------- main


class MainScreen(Screen):
    """Stage 2: proposal, ECU state, live lap, history, cost per query, status bar."""

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Horizontal(id="top"):
            with Vertical(id="left"):
                yield ProposalPanel(id="proposal", classes="panel")
                yield EcuPanel(id="ecu", classes="panel")
            yield LapView(id="lap", classes="panel")
        with Horizontal(id="bottom"):
            yield HistoryTable(id="history", classes="panel")
            with Vertical(id="right"):
                yield Static(id="best", classes="panel")
                yield CostPlot(id="costplot", classes="panel")
        yield StatusBar(id="status")
        yield Footer()


# ---------------------------------------------------------------------------------- setup


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what}: {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what}: {n} comma-separated finite numbers, got {text!r}")
    return values


def _failure_handling(text: str) -> dict[str, object]:
    """The setup form's P(complete) field as SessionConfig arguments (empty: fixed cost only)."""
    if not text:
        return {"failure_handling": "fixed"}
    try:
        return {"failure_handling": "aware", "p_min": float(text)}
    except ValueError:
        raise ValueError(f"P(complete) must be a number in (0, 1), got {text!r}") from None


class SessionSetupScreen(Screen[dict]):
    """A new session file: stage-1 scenario, safe envelope, weights, failure cost, manual θ,
    the least P(complete) of a failure-aware proposal.

    Dismisses with the ``SessionConfig`` keyword arguments once they pass the session's own
    checks and name a known scenario; an error is shown here and the form keeps what was typed.
    The app shows any error of creating the file here too.
    """

    BINDINGS: ClassVar[list[Binding]] = [Binding("ctrl+s", "create", "create session")]

    def __init__(self, path: str, default_scenario: str) -> None:
        super().__init__()
        self._path, self._scenario = path, default_scenario

    def compose(self) -> ComposeResult:
        from sim_ecu.scenarios import SCENARIO_NAMES
        from tuner.feasibility import DEFAULT_P_MIN
        from tuner.objective import CAR_FAILURE_COST, DEFAULT_WEIGHTS
        from tuner.session_records import MANUAL_THETA

        yield Header(show_clock=False)
        with VerticalScroll(id="setup"):
            yield Label(f"New session {self._path}", classes="title")
            yield Label(f"Stage-1 scenario (simulation plant; one of {', '.join(SCENARIO_NAMES)})")
            yield Input(self._scenario, id="scenario")
            yield Label("Safe envelope, physical: name=min:max,… (empty = the controller's table)")
            yield Input("", id="envelope", placeholder="k_p=0:0.06,t_d=0.01:0.3")
            yield Label("Cost weights w1,w2,w3 (RMS e_y, RMS e_ψ, RMS δ̈)")
            yield Input(",".join(f"{w:g}" for w in DEFAULT_WEIGHTS), id="weights")
            yield Label("Failure cost (J of a failed lap on the car)")
            yield Input(f"{CAR_FAILURE_COST:g}", id="failure_cost")
            yield Label("Manual baseline θ, normalised (6 numbers in [0,1])")
            yield Input(",".join(f"{t:g}" for t in MANUAL_THETA), id="manual_theta")
            yield Label("Least P(lap completes) of a proposal (failure-aware; empty = the "
                        "paper's fixed failure cost only)")
            yield Input(f"{DEFAULT_P_MIN:g}", id="p_min")
            yield Static(id="setup-error", classes="error")
            yield Button("Create session", id="create", variant="primary")
        yield Footer()

    def _value(self, wid: str) -> str:
        return self.query_one(f"#{wid}", Input).value.strip()

    def show_error(self, message: str) -> None:
        self.query_one("#setup-error", Static).update(Text(message, style="bold red"))

    @on(Button.Pressed, "#create")
    def action_create(self) -> None:
        from dbc.envelope import Envelope, EnvelopeSpecError
        from sim_ecu.scenarios import get_scenario
        from tuner.session_records import SessionConfig

        try:
            envelope_text = self._value("envelope")
            envelope = Envelope.parse(envelope_text).as_dict() if envelope_text else None
            failure = self._value("failure_cost")
            try:
                failure_cost = float(failure)
            except ValueError:
                raise ValueError(f"failure cost must be a number, got {failure!r}") from None
            config = {
                "scenario": self._value("scenario"),
                "envelope": envelope,
                "weights": _floats(self._value("weights"), 3, "cost weights"),
                "failure_cost": failure_cost,
                "manual_theta": _floats(self._value("manual_theta"), 6, "manual θ"),
                **_failure_handling(self._value("p_min")),
            }
            get_scenario(config["scenario"])  # stage 1 simulates it: an unknown name is an error
            SessionConfig(**config)  # the session's checks (SessionError is a ValueError)
        except (ValueError, EnvelopeSpecError) as exc:
            self.show_error(str(exc))
            return
        self.dismiss(config)


# ---------------------------------------------------------------------------------- stage 1


class Stage1Screen(Screen):
    """Build the LF data set: run stage 1 on the simulator (live progress and costs) or load one.

    The app runs the work in a thread worker and reports back through :meth:`progress`.
    """

    BINDINGS: ClassVar[list[Binding]] = [Binding("ctrl+r", "run", "run stage 1"), Binding("ctrl+l", "load", "load LF file")]

    def __init__(self, scenario: str) -> None:
        super().__init__()
        self._scenario = scenario
        self._costs: list[float] = []

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="stage1"):
            yield Label(f"Stage 1 — simulation on scenario {self._scenario!r}: the session has no "
                        "low-fidelity data set yet.", classes="title")
            with Horizontal(classes="row"):
                yield Label("IPV runs")
                yield Input("40", id="n_ipv")
                yield Label("EI runs")
                yield Input("40", id="n_ei")
                yield Label("seed")
                yield Input("0", id="seed")
                yield Button("Run stage 1", id="run", variant="primary")
            with Horizontal(classes="row"):
                yield Label("or load LF file")
                yield Input("", id="lf_path", placeholder="LF.json (from hil-tune stage1)")
                yield Button("Load", id="load")
            yield ProgressBar(id="s1-progress", show_eta=True)
            yield Static(id="s1-status")
            yield PlotextPlot(id="s1-plot")
        yield Footer()

    def counts(self) -> tuple[int, int, int]:
        """(n_ipv, n_ei, seed) as typed; ValueError naming the bad field."""
        out = []
        for wid in ("n_ipv", "n_ei", "seed"):
            text = self.query_one(f"#{wid}", Input).value.strip()
            try:
                v = int(text)
            except ValueError:
                raise ValueError(f"{wid}: a whole number, got {text!r}") from None
            if v < 0:
                raise ValueError(f"{wid} must be >= 0")
            out.append(v)
        return out[0], out[1], out[2]

    def lf_path(self) -> str:
        return self.query_one("#lf_path", Input).value.strip()

    def set_status(self, message: str, error: bool = False) -> None:
        self.query_one("#s1-status", Static).update(
            Text(message, style="bold red" if error else ""))

    def set_busy(self, busy: bool) -> None:
        for b in self.query(Button):
            b.disabled = busy

    def progress(self, done: int, total: int, cost: float) -> None:
        """One more simulated run: advance the bar and the live cost plot."""
        self._costs.append(cost)
        self.query_one("#s1-progress", ProgressBar).update(total=total, progress=done)
        plot = self.query_one("#s1-plot", PlotextPlot)
        plt = plot.plt
        plt.clear_data()
        plt.clear_figure()
        plt.title("stage 1: J per simulated run")
        xs = list(range(1, len(self._costs) + 1))
        plt.scatter(xs, self._costs, marker="●")
        plt.plot(xs, np.minimum.accumulate(self._costs).tolist(), color="green")
        plot.refresh()
        self.set_status(f"run {done}/{total}: J = {cost:.4f}, best {min(self._costs):.4f}")

    @on(Button.Pressed, "#run")
    def action_run(self) -> None:
        self.app.action_run_stage1()  # type: ignore[attr-defined]

    @on(Button.Pressed, "#load")
    def action_load(self) -> None:
        self.app.action_load_lf()  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------------- dialogs


def theta_change_table(on_ecu: Sequence[float] | None, new: Sequence[float]) -> Table:
    """Physical θ now on the ECU next to the one about to be written, with the change."""
    table = Table(title="θ change (physical units)", expand=True)
    for col in ("name", "on ECU", "new", "change", "unit"):
        table.add_column(col, justify="left" if col in ("name", "unit") else "right")
    new_p = to_physical(np.asarray(new, dtype=float))
    old_p = None if on_ecu is None else np.asarray(on_ecu, dtype=float)
    for i, spec in enumerate(THETA_TABLE):
        if old_p is None:
            old, change = "unknown", ""
        else:
            old = f"{old_p[i]:.5g}"
            d = new_p[i] - old_p[i]
            rel = "" if old_p[i] == 0 else f" ({100 * d / abs(old_p[i]):+.0f} %)"
            change = "=" if abs(d) < 1e-12 else f"{d:+.4g}{rel}"
        table.add_row(spec.name, old, f"{new_p[i]:.5g}", change, spec.unit)
    return table


class ConfirmWriteScreen(ModalScreen[bool]):
    """Write θ to the car? Shows the change from the set now on the ECU; y confirms."""

    BINDINGS: ClassVar[list[Binding]] = [Binding("y", "answer(True)", "write"), Binding("n,escape", "answer(False)", "cancel")]

    def __init__(self, trial_no: int, on_ecu_label: str, on_ecu: Sequence[float] | None,
                 new: Sequence[float]) -> None:
        super().__init__()
        self._title = f"Write trial {trial_no}'s θ to the ECU (now on the ECU: {on_ecu_label})?"
        self._table = theta_change_table(on_ecu, new)

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(self._title, classes="title")
            yield Static(self._table)
            yield Label("y: write   n / Esc: cancel")

    def action_answer(self, value: bool) -> None:
        self.dismiss(value)


class QuestionScreen(ModalScreen[bool]):
    """A yes/no question (quit during a lap, …)."""

    BINDINGS: ClassVar[list[Binding]] = [Binding("y", "answer(True)", "yes"), Binding("n,escape", "answer(False)", "no")]

    def __init__(self, question: str) -> None:
        super().__init__()
        self._question = question

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(self._question, classes="title")
            yield Label("y: yes   n / Esc: no")

    def action_answer(self, value: bool) -> None:
        self.dismiss(value)


class BaselineScreen(ModalScreen[str | None]):
    """Which baseline to drive: the manual θ or the best θ of the simulation."""

    BINDINGS: ClassVar[list[Binding]] = [
        Binding("m", "pick('baseline-manual')", "manual θ"),
        Binding("s", "pick('baseline-sim')", "best from sim"),
        Binding("escape", "pick(None)", "cancel"),
    ]

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label("Run a baseline lap", classes="title")
            yield Label("m: the manually tuned θ   s: the best θ of stage 1   Esc: cancel")

    def action_pick(self, kind: str | None) -> None:
        self.dismiss(kind)


class NoteScreen(ModalScreen[str | None]):
    """Why the aborted lap is discarded (an external reason: traffic, track, driver)."""

    BINDINGS: ClassVar[list[Binding]] = [Binding("escape", "cancel", "cancel")]

    def __init__(self, trial_no: int) -> None:
        super().__init__()
        self._trial_no = trial_no

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(f"Discard trial {self._trial_no}: kept with a note, never given to the "
                        "model. Reason?", classes="title")
            yield Input(placeholder="e.g. traffic on track", id="note")
            yield Static(id="note-error", classes="error")
            yield Label("Enter: discard   Esc: cancel")

    @on(Input.Submitted, "#note")
    def submitted(self, event: Input.Submitted) -> None:
        text = event.value.strip()
        if not text:
            self.query_one("#note-error", Static).update(
                Text("a discarded lap needs a reason", style="bold red"))
            return
        self.dismiss(text)

    def action_cancel(self) -> None:
        self.dismiss(None)


def session_config_text(config) -> str:
    """The session's configuration in one short line (for the main screen)."""
    env = "controller table" if not config.envelope else json.dumps(config.envelope)
    aware = (f"  P(complete) >= {config.p_min:g}" if config.failure_handling == "aware"
             else "  (fixed cost only)")
    return (f"scenario {config.scenario}  weights {','.join(f'{w:g}' for w in config.weights)}  "
            f"failure cost {config.failure_cost:g}{aware}  "
            f"model {config.model_kind}/{config.acquisition}  envelope {env}")


__all__ = [
    "BaselineScreen",
    "ConfirmWriteScreen",
    "MainScreen",
    "NoteScreen",
    "QuestionScreen",
    "SessionSetupScreen",
    "Stage1Screen",
    "session_config_text",
    "theta_change_table",
]
