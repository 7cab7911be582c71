"""The operator console: one stage-2 session on the car, driven from the keyboard.

What a key does depends on where the trial stands; :meth:`ConsoleApp.check_action` is the one
place that says which keys are live (the footer shows every key always, dimmed when not live).
The steps themselves — write θ, drive a lap, tell the outcome, resolve an abort — are
:mod:`hil_bridge.stage2`'s, shared with the headless demo.

Threads: Textual's event loop runs the UI and every session call (SQLite connections stay in
the thread that opened them). The ECU client runs on a loop of its own
(:class:`~hil_bridge.background_client.BackgroundClient`), so a slow render never delays the
heartbeat; the model fit runs in a worker process, stage 1 (before the bus is opened) in a
thread worker. Abort is sent from the key handler
itself (``abort_now``), never queued behind a worker.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from contextlib import ExitStack, suppress
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
from rich.text import Text
from textual.app import App
from textual.binding import Binding
from textual.css.query import NoMatches
from textual.widget import Widget
from textual.widgets import Static
from textual.worker import WorkerCancelled, WorkerFailed

from dbc.lap_contract import DT
from hil_bridge.background_client import BackgroundClient
from hil_bridge.console.screens import (
    BaselineScreen,
    ConfirmWriteScreen,
    MainScreen,
    NoteScreen,
    QuestionScreen,
    SessionSetupScreen,
    Stage1Screen,
    session_config_text,
)
from hil_bridge.console.widgets import (
    CostPlot,
    EcuPanel,
    HistoryTable,
    LapPicture,
    LapView,
    ProposalPanel,
    StatusBar,
)
from hil_bridge.heap_freeze import freeze_heap
from hil_bridge.proposer_process import PrecomputedProposer
from hil_bridge.recorder import Sample
from hil_bridge.sim_objective import LF_SCENARIO
from tuner.objective import cost_terms
from tuner.session import Session, SessionConfig, SessionError, Trial

W = TypeVar("W", bound=Widget)

LIVE_REFRESH_S = 0.25  # live lap view; plotext renders in Python, so not faster
STATUS_REFRESH_S = 0.5
WORKER_START_TIMEOUT_S = 60.0


def lap_picture(samples: list[Sample], weights: tuple[float, float, float]) -> LapPicture | None:
    """The live view's numbers from the samples so far (J over every sample, not the thinned)."""
    if not samples:
        return None
    k = np.fromiter((s.k for s in samples), dtype=float, count=len(samples))
    order = np.argsort(k, kind="stable")
    col = {name: np.array([getattr(samples[i], name) for i in order], dtype=float)
           for name in ("e_y", "e_psi", "delta")}
    last = samples[int(order[-1])]
    running = None
    if len(samples) >= 3:
        running = cost_terms(col["e_y"], col["e_psi"], col["delta"], DT, weights).cost
    return LapPicture(t=k[order] * DT, e_y=col["e_y"], e_psi=col["e_psi"], delta=col["delta"],
                      progress=float(last.progress), speed=float(last.speed),
                      max_abs_e_y=float(np.max(np.abs(col["e_y"]))), running_cost=running)


class ConsoleApp(App):
    """``hil-tune console``: the session file, the bus (embedded simulated car by default)."""

    CSS_PATH = "console.tcss"
    TITLE = "hil-tune console"
    BINDINGS: ClassVar[list[Binding]] = [
        Binding("n", "propose", "next proposal"),
        Binding("w", "write", "write θ"),
        Binding("s", "start", "start lap"),
        Binding("a", "abort", "ABORT"),
        Binding("f", "mark_failure", "failure"),
        Binding("d", "discard", "discard"),
        Binding("b", "baseline", "baseline"),
        Binding("q", "quit_console", "quit"),
        Binding("ctrl+q", "quit_console", "quit", show=False, priority=True),
    ]

    def __init__(
        self,
        session_path: str | Path = "session.db",
        *,
        interface: str | None = None,
        channel: str | None = None,
        time_scale: float = 1.0,
        scenario: str | None = None,
        log_dir: str | Path | None = None,
        stage1_init: int = 8,
        car_options: Mapping[str, Any] | None = None,
        write_protocol: str = "dbc",
        a2l: str | None = None,
        log_format: str = "mcap",
        bus_source: str | None = None,
    ) -> None:
        """``scenario`` and ``car_options`` are for the embedded car (default: its
        :data:`~hil_bridge.simulated_car.DEFAULT_SCENARIO`); ``car_options`` go to
        :func:`hil_bridge.simulated_car.embedded_car` (tests relax its heartbeat watchdog on a
        loaded machine). ``write_protocol`` "dbc" or "xcp" (with ``a2l``, default the packaged
        one); ``log_format`` of the per-lap logs "mcap" or "mf4"; ``bus_source`` says where the
        interface and channel came from (status bar; default: the command line)."""
        super().__init__()
        if (interface is None) != (channel is None):
            raise ValueError("give both interface and channel, or neither (embedded car)")
        if (car_options or scenario) and interface is not None:
            raise ValueError("scenario and car options are for the embedded car, not a real bus")
        if not (time_scale >= 0 and math.isfinite(time_scale)):
            raise ValueError(f"time scale must be a finite number >= 0, got {time_scale}")
        self.session_path = Path(session_path)
        self.interface, self.channel = interface, channel
        self.time_scale, self.scenario = time_scale, scenario
        self.log_dir = Path(log_dir) if log_dir else self.session_path.with_name(
            self.session_path.stem + "_logs")
        self.stage1_init = stage1_init
        self.car_options = dict(car_options or {})
        from hil_bridge.xcp_writer import make_writer

        make_writer(write_protocol, a2l)  # fail now (UserError) on an unusable A2L
        self.write_protocol, self.a2l, self.log_format = write_protocol, a2l, log_format
        self.bus_source = bus_source or ("embedded default" if interface is None
                                         else "command line")
        self.session: Session | None = None
        self.client: Any = None
        self._resources = ExitStack()  # the embedded car or the real bus
        self._client_to_close: BackgroundClient | None = None
        self.bus: Any = None  # the tool's python-can bus, once connected
        self.connect_text = "waiting for the session"
        self._proposer = PrecomputedProposer()
        # now, before Textual replaces stdio (multiprocessing passes stderr's fd to its helper)
        self._proposer.warm_up()
        self.trial: Trial | None = None  # the open trial (pending or running)
        self.unresolved: int | None = None  # aborted lap waiting for f / d
        self.confirmed: Any = None  # WriteResult of the open trial, once acknowledged
        self._set_trials: dict[int, int] = {}  # set id written -> trial number
        self.ack_text: str | Text = "–"
        self.lap_text: str | Text = "no lap yet"
        self.busy: str | None = None  # "proposing" | "writing" | "lap": one operation at a time
        self.samples: list[Sample] = []
        self._samples_drawn = 0
        self.last_result: Any = None
        self.last_log: Path | None = None
        self.errors: list[str] = []
        self.live_updates = True  # False freezes the live widgets (snapshot tests)
        self.main: MainScreen | None = None

    # ------------------------------------------------------------------ start-up and shutdown

    def on_mount(self) -> None:
        if self.session_path.exists():
            self._open_session()
        else:
            self.push_screen(SessionSetupScreen(str(self.session_path), LF_SCENARIO),
                             self._create_session)

    def _open_session(self) -> None:
        try:
            self.session = Session.open(self.session_path, proposer=self._proposer)
        except SessionError as exc:
            self.exit(return_code=2, message=f"hil-tune console: error: {exc}")
            return
        self._after_session()

    def _create_session(self, values: dict | None) -> None:
        if values is None:
            self.exit(return_code=2, message="no session created")
            return
        try:
            config = SessionConfig(**values)
            self.session = Session.create(self.session_path, config, proposer=self._proposer)
        except SessionError as exc:
            screen = SessionSetupScreen(str(self.session_path), LF_SCENARIO)
            self.push_screen(screen, self._create_session)
            message = str(exc)
            self.call_after_refresh(lambda: screen.show_error(message))
            return
        self._after_session()

    def _after_session(self) -> None:
        assert self.session is not None
        interrupted = [t.number for t in self.session.trials() if t.status == "interrupted"]
        if interrupted:
            self.notify(f"trial(s) {', '.join(map(str, interrupted))} were running when the "
                        "console stopped: marked interrupted (not given to the model)",
                        severity="warning", timeout=10)
        if self.session.lf_summary() is None:
            self.push_screen(Stage1Screen(self.session.config.scenario or "nominal"))
        else:
            self._show_main()

    def _show_main(self) -> None:
        self.main = MainScreen()
        self.switch_screen(self.main) if isinstance(self.screen, Stage1Screen) else \
            self.push_screen(self.main)
        self.call_after_refresh(self._main_ready)

    def _main_ready(self) -> None:
        if not self.is_running:  # the refresh it waited for came as the app closed
            return
        assert self.session is not None
        self.sub_title = f"{self.session_path.name}  —  {session_config_text(self.session.config)}"
        open_trial = next((t for t in self.session.trials() if t.status in ("pending", "running")),
                          None)
        self.trial = open_trial
        self.refresh_session_view()
        self.show_lap()
        self.show_ecu()
        assert self.main is not None
        self.main.set_interval(LIVE_REFRESH_S, self._refresh_live)
        self.main.set_interval(STATUS_REFRESH_S, self.show_status)
        self.run_worker(self._connect(), name="connect", group="bus")

    async def _connect(self) -> None:
        from dbc.envelope import Envelope, EnvelopeSpecError
        from dbc.errors import HilTunerError

        assert self.session is not None
        try:
            envelope = Envelope.from_mapping(self.session.config.envelope or {})
        except EnvelopeSpecError as exc:
            self.report_error(f"the session's envelope is unusable: {exc}")
            return
        self.connect_text = "starting the model worker…"
        self.show_status()
        try:
            await self._proposer.ready(WORKER_START_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - the fit would fail later with its own message
            self.report_error(f"model worker did not start ({exc!r}); proposals may stall")
        self.connect_text = "connecting…"
        try:
            if self.interface is None:
                from hil_bridge.simulated_car import DEFAULT_SCENARIO, open_embedded_bus

                self.scenario = self.scenario or DEFAULT_SCENARIO
                bus = self._resources.enter_context(
                    open_embedded_bus(scenario=self.scenario, time_scale=self.time_scale,
                                      **self.car_options))
            else:
                from dbc.bus import open_bus

                bus = open_bus(self.interface, self.channel)
                self._resources.callback(bus.shutdown)
            self.bus = bus
            from hil_bridge.xcp_writer import make_writer

            client = BackgroundClient(bus, envelope=envelope,
                                      writer=make_writer(self.write_protocol, self.a2l))
            self._client_to_close = client
            await client.start()
        except HilTunerError as exc:
            self.connect_text = f"failed ({exc})"
            self.report_error(f"cannot connect to the ECU: {exc}")
            return
        self.client = client
        freeze_heap()
        self.refresh_bindings()
        self.show_status()

    async def _disconnect(self) -> None:
        """Close the client (it aborts a running lap), the lap log, the bus, the session."""
        from hil_bridge.stage2 import close_lap_log

        client, self.client, self._client_to_close = self._client_to_close, None, None
        if client is not None:
            try:
                await client.close()
            finally:
                await close_lap_log(client)
        self._resources.close()
        self._proposer.close()
        if self.session is not None:
            self.session.close()
            self.session = None

    async def on_unmount(self) -> None:
        await self._disconnect()

    # ------------------------------------------------------------------ which keys are live

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        """True: live. None: shown dimmed (the footer always lists the same keys)."""
        if action not in {b.action for b in self.BINDINGS}:
            return True
        on_main = self.main is not None and self.session is not None
        live = {
            "propose": on_main and self.busy is None and self.unresolved is None
            and (self.trial is None or (self.trial.kind == "proposal"
                                        and self.trial.status == "pending")),
            "baseline": on_main and self.busy is None and self.unresolved is None
            and self.trial is None,
            "write": on_main and self.client is not None and self.busy is None
            and self.trial is not None and self.trial.status == "pending",
            "start": on_main and self.client is not None and self.busy is None
            and self.trial is not None and self.trial.status == "pending"
            and self.confirmed is not None,
            "abort": self.client is not None,
            "mark_failure": self.unresolved is not None and self.busy is None,
            "discard": self.unresolved is not None and self.busy is None,
            "quit_console": True,
        }[action]
        return True if live else None

    def _set_busy(self, what: str | None) -> None:
        self.busy = what
        self.refresh_bindings()
        self.show_ecu()

    # ------------------------------------------------------------------ n: next proposal

    def action_propose(self) -> None:
        self._set_busy("proposing")
        self.run_worker(self._propose(), name="propose", group="op", exclusive=True)

    async def _propose(self) -> None:
        session = self.session
        assert session is not None
        try:
            pending = next((t for t in session.trials() if t.status == "pending"), None)
            if pending is None:
                req = session.proposal_request()
                self.ack_text = f"fitting {req.kind} on {len(req.Y_lf)} LF + {len(req.Y_hf)} " \
                                "real laps…"
                self.show_ecu()
                await self._proposer.prepare(*req.data, **req.options)
            self._new_trial(session.propose())
        except (SessionError, ValueError, RuntimeError, ArithmeticError) as exc:
            self.report_error(f"no proposal: {exc}")
        finally:
            self._set_busy(None)

    def _new_trial(self, trial: Trial) -> None:
        self.trial, self.confirmed = trial, None
        self.ack_text = "not written (w writes θ to the ECU)"
        self.refresh_session_view()

    # ------------------------------------------------------------------ b: baseline

    def action_baseline(self) -> None:
        self.push_screen(BaselineScreen(), self._add_baseline)

    def _add_baseline(self, kind: str | None) -> None:
        if kind is None or self.session is None:
            return
        try:
            self._new_trial(self.session.add_baseline(kind))
        except SessionError as exc:
            self.report_error(str(exc))
        self.refresh_bindings()

    # ------------------------------------------------------------------ w: write θ (y confirms)

    def action_write(self) -> None:
        assert self.trial is not None
        label, theta = self.ecu_set()
        self.push_screen(ConfirmWriteScreen(self.trial.number, label, theta, self.trial.theta),
                         self._write_confirmed)

    def _write_confirmed(self, yes: bool | None) -> None:
        if yes and self.trial is not None:
            self._set_busy("writing")
            self.run_worker(self._write(self.trial), name="write", group="op", exclusive=True)

    async def _write(self, trial: Trial) -> None:
        import can

        from dbc.envelope import EnvelopeError
        from hil_bridge.client import ClientStateError, ParamWriteError
        from hil_bridge.stage2 import write_trial

        self.confirmed = None
        self.ack_text = Text(f"writing trial {trial.number}…", style="yellow")
        self.show_ecu()
        try:
            result = await write_trial(self.client, trial, log_dir=self.log_dir,
                                       log_format=self.log_format)
        except (ParamWriteError, EnvelopeError, ClientStateError, can.CanError) as exc:
            self.ack_text = Text(f"NOT confirmed: {exc}", style="bold red")
            self.report_error(f"write of trial {trial.number} failed: {exc}")
        else:
            self.confirmed = result
            self._set_trials[result.set_id] = trial.number
            how = ("written over XCP, read back by upload" if self.write_protocol == "xcp" else
                   f"CRC 0x{result.set_crc:08X} matches ({result.attempts} attempt(s))")
            self.ack_text = Text(f"confirmed: set {result.set_id}, {how}", style="bold green")
        finally:
            self._set_busy(None)

    # ------------------------------------------------------------------ s: start the lap

    def action_start(self) -> None:
        assert self.trial is not None
        self.samples, self._samples_drawn = [], 0
        self._set_busy("lap")
        self.run_worker(self._drive(self.trial), name="lap", group="lap", exclusive=True)

    def _on_sample(self, sample: Sample) -> None:
        self.samples.append(sample)  # list.append is atomic: safe from any thread

    async def _drive(self, trial: Trial) -> None:
        import can

        from hil_bridge.client import ClientStateError, NoConfirmedSet
        from hil_bridge.stage2 import drive_trial, lap_log_path

        session = self.session
        assert session is not None
        self.last_log = lap_log_path(self.log_dir, trial.number, self.log_format)
        self.lap_text = Text(f"trial {trial.number} running", style="bold cyan")
        self.trial = trial
        try:
            told, result = await drive_trial(session, self.client, trial, log_dir=self.log_dir,
                                             on_sample=self._on_sample,
                                             log_format=self.log_format)
        except (NoConfirmedSet, ClientStateError, SessionError, can.CanError) as exc:
            # the lap's outcome is unknown: the trial stays open, the operator sees why
            self.report_error(f"lap of trial {trial.number} failed to run: {exc}")
            self.lap_text = Text(f"trial {trial.number}: lap error {exc}", style="bold red")
            told, result = session.trial(trial.number), None
        self.last_result = result
        self.trial = told if told.status in ("pending", "running") else None
        self.confirmed = None
        if result is not None:
            self.lap_text = self._lap_outcome_text(told, result)
            if result.status == "aborted" and told.status == "running":
                self.unresolved = told.number  # an operator abort: f or d decides
        self._samples_drawn = -1  # redraw once with the final samples
        self._set_busy(None)
        self.refresh_session_view()

    @staticmethod
    def _lap_outcome_text(trial: Trial, result: Any) -> Text:
        if result.status == "completed":
            return Text(f"trial {trial.number} completed: J = {trial.cost:.4f}, "
                        f"lap {result.lap_time:.2f} s", style="bold green")
        if result.status == "aborted":
            return Text(f"trial {trial.number} ABORTED ({result.reason}): f = controller "
                        "failure, d = discard (external reason)", style="bold yellow")
        return Text(f"trial {trial.number} {trial.status.upper()}: {result.reason}",
                    style="bold red")

    # ------------------------------------------------------------------ a: abort, f / d

    def action_abort(self) -> None:
        """Straight to the bus: no worker, no queue."""
        from dbc import AbortReason

        if self.client is None:
            return
        self.client.abort_now(AbortReason.OPERATOR)
        self.lap_text = Text("ABORT sent", style="bold red")
        self.show_ecu()

    def action_mark_failure(self) -> None:
        self._resolve(as_failure=True, note=None)

    def action_discard(self) -> None:
        if self.unresolved is not None:
            self.push_screen(NoteScreen(self.unresolved),
                             lambda note: note and self._resolve(as_failure=False, note=note))

    def _resolve(self, *, as_failure: bool, note: str | None) -> None:
        from hil_bridge.stage2 import resolve_abort

        if self.unresolved is None or self.session is None:
            return
        try:
            t = resolve_abort(self.session, self.unresolved, as_failure=as_failure, note=note)
        except SessionError as exc:
            self.report_error(str(exc))
            return
        self.unresolved, self.trial = None, None
        self.lap_text = Text(f"trial {t.number} marked {t.status}"
                             + (f" ({t.note})" if t.note else ""), style="bold")
        self.refresh_session_view()
        self.refresh_bindings()

    # ------------------------------------------------------------------ q: quit

    def action_quit_console(self) -> None:
        if self.busy == "lap":
            self.push_screen(QuestionScreen("A lap is running. Abort it and quit? (the trial "
                                            "stays open and shows as interrupted when reopened)"),
                             self._quit_answer)
        else:
            self.run_worker(self._quit(), group="quit")

    def _quit_answer(self, yes: bool | None) -> None:
        if yes:
            self.run_worker(self._quit(abort_lap=True), group="quit")

    async def _quit(self, abort_lap: bool = False) -> None:
        """Quitting mid-lap cancels the lap (the client sends ABORT SHUTDOWN); the trial is left
        ``running`` — its outcome is unknown — and a reopen shows it interrupted."""
        if abort_lap:
            lap_workers = [w for w in self.workers if w.group == "lap"]
            for w in lap_workers:
                w.cancel()
            for w in lap_workers:
                with suppress(WorkerCancelled, WorkerFailed):
                    await w.wait()
        await self._disconnect()
        if self.errors:  # the exit status says so: a script or shell sees the session had errors
            self.exit(return_code=1, message=f"hil-tune console: {len(self.errors)} error(s) "
                      f"during the session, the last: {self.errors[-1]}")
        else:
            self.exit(return_code=0)

    # ------------------------------------------------------------------ stage 1

    def action_run_stage1(self) -> None:
        screen = self.screen
        if not isinstance(screen, Stage1Screen) or self.session is None:
            return
        try:
            n_ipv, n_ei, seed = screen.counts()
        except ValueError as exc:
            screen.set_status(str(exc), error=True)
            return
        screen.set_busy(True)
        screen.set_status("stage 1 running…")
        self.run_worker(lambda: self._stage1(screen, n_ipv, n_ei, seed), thread=True,
                        name="stage1", group="stage1", exclusive=True)

    def _stage1(self, screen: Stage1Screen, n_ipv: int, n_ei: int, seed: int) -> None:
        """Runs in a thread: simulations and GP fits; the UI hears of each run."""
        import torch

        from hil_bridge.sim_objective import sim_objective
        from tuner.stage1 import run_stage1

        torch.set_num_threads(1)
        assert self.session is not None
        scenario = self.session.config.scenario or "nominal"
        progress: Callable[[int, int, dict], None] = lambda i, n, rec: self.call_from_thread(
            screen.progress, i, n, float(rec["cost"]))
        try:
            weights = self.session.config.weights  # J must mean the same in both fidelities
            lf = run_stage1(sim_objective(scenario, weights=weights), n_init=self.stage1_init,
                            n_ipv=n_ipv, n_ei=n_ei, seed=seed, progress=progress,
                            scenario=scenario, weights=weights)
        except (ValueError, RuntimeError) as exc:  # shown; the operator may retry or load a file
            self.call_from_thread(screen.set_status, f"stage 1 failed: {exc}", True)
            self.call_from_thread(screen.set_busy, False)
            return
        self.call_from_thread(self._lf_ready, lf)

    def action_load_lf(self) -> None:
        from tuner.lf_dataset import LFDataset, LFDatasetError

        screen = self.screen
        if not isinstance(screen, Stage1Screen):
            return
        path = screen.lf_path()
        if not path:
            screen.set_status("type the path of an LF file (hil-tune stage1 --out)", error=True)
            return
        try:
            lf = LFDataset.load(path)
        except LFDatasetError as exc:
            screen.set_status(str(exc), error=True)
            return
        self._lf_ready(lf)

    def _lf_ready(self, lf: Any) -> None:
        assert self.session is not None
        try:
            self.session.set_lf_data(lf)
        except SessionError as exc:
            screen = self.screen
            if isinstance(screen, Stage1Screen):
                screen.set_status(str(exc), error=True)
                screen.set_busy(False)
            return
        self._show_main()

    # ------------------------------------------------------------------ views

    def report_error(self, message: str) -> None:
        self.errors.append(message)
        self.notify(message, severity="error", timeout=8)
        self.show_status()

    def _on_main(self, kind: type[W], selector: str | None = None) -> W | None:
        """The main screen's widget, or None while that screen is not composed or the app is
        closing.

        Timers and workers outlive the screen's children by a frame at start-up and at exit
        (Textual prunes a closing app's widgets from the leaves up, so a widget found then may
        already have lost its own children); a refresh that lands then has nothing to draw,
        which is not an error.
        """
        if self.main is None or not self.is_running:
            return None
        try:
            return self.main.query_one(selector or kind, kind)
        except NoMatches:
            return None

    def refresh_session_view(self) -> None:
        if self.session is None:
            return
        panel, table, plot = (self._on_main(ProposalPanel), self._on_main(HistoryTable),
                              self._on_main(CostPlot))
        best_box = self._on_main(Static, "#best")
        if panel is None or table is None or plot is None or best_box is None:
            return
        trials = self.session.trials()
        best = self.session.best()
        panel.show(self.trial)
        table.show(trials, None if best is None else best.number)
        plot.show(trials)
        lf = self.session.lf_summary()
        best_text = Text.assemble(
            ("best so far  ", "bold"),
            "none yet" if best is None else
            f"trial {best.number} ({best.kind}): J = {best.cost:.4f}",
            "\n", ("best in simulation  ", "bold"),
            "–" if lf is None else f"J = {lf['best_cost']:.4f} ({lf['n']} LF runs, "
            f"{lf['n_failed']} failed)",
        )
        best_box.update(best_text)
        self.show_ecu()
        self.refresh_bindings()

    def ecu_set(self) -> tuple[str, np.ndarray | None]:
        """What the ECU's heartbeat says it runs, and its physical θ if this console wrote it."""
        if self.client is None:
            return "not connected", None
        health, confirmed = self.client.health, self.client.confirmed
        active = health.ecu_active_set_id
        if active is None:
            return "no ECU heartbeat yet", None
        if confirmed is not None and active == confirmed.set_id:
            trial = self._set_trials.get(active)
            label = f"set {active}" + (f" (trial {trial})" if trial is not None else "")
            return label, np.asarray(confirmed.theta_physical, dtype=float)
        if active == 0:
            return "set 0: the ECU's built-in safe set (values not known here)", None
        return f"set {active}, not written by this console (values not known here)", None

    def show_ecu(self) -> None:
        panel = self._on_main(EcuPanel)
        if panel is None:
            return
        busy = f"  [{self.busy}…]" if self.busy else ""
        panel.show(ecu_set=self.ecu_set()[0], ack=self.ack_text,
                   lap_state=Text.assemble(self.lap_text, busy))

    def show_lap(self) -> None:
        view = self._on_main(LapView)
        if view is None or self.session is None:
            return
        view.show(lap_picture(list(self.samples), self.session.config.weights))

    def _refresh_live(self) -> None:
        if not self.live_updates or len(self.samples) == self._samples_drawn:
            return
        self._samples_drawn = len(self.samples)
        self.show_lap()

    def status_text(self) -> Text:
        """Interface/channel, heartbeat, frame rates, errors, log file (from the client's health)."""
        if self.interface is None:
            channel = getattr(self.bus, "channel_id", "…")
            where = f"virtual:{channel} (embedded {self.scenario} ×{self.time_scale:g})"
        else:
            where = f"{self.interface}:{self.channel}"
        source = f" [{self.bus_source}; θ via {self.write_protocol.upper()}]"
        parts: list[Any] = [(where, "bold"), source]
        if self.client is None:
            parts.append((f"  not connected: {self.connect_text}", "bold red"))
        else:
            parts.append("  ")
            parts.append(health_text(self.client.health))
        n_err = len(self.errors)
        parts.append(("  errors " + str(n_err), "bold red" if n_err else ""))
        if n_err:
            parts.append(f" (last: {self.errors[-1][:60]})")
        parts.append(f"  log {self.last_log or '–'}")
        return Text.assemble(*parts)

    def show_status(self) -> None:
        bar = self._on_main(StatusBar)
        if bar is None or not self.live_updates:
            return
        bar.show(self.status_text())


#: DecodeStats fields that count frames the codec dropped.
_REJECTIONS = ("not_data_frame", "unknown_id", "wrong_dlc", "bad_crc", "duplicate", "malformed")


def health_text(h: Any) -> Text:
    """The client's health in one line: ECU heartbeat, lap state, frame rates, bus errors."""
    parts: list[Any] = []
    age = h.ecu_heartbeat_age_s
    if age is None:
        parts.append(("ECU: no heartbeat", "bold red"))
    elif age > 0.5:
        parts.append((f"ECU SILENT {age:.1f} s", "bold red"))
    else:
        parts.append((f"ECU ♥ {h.ecu_mode}", "bold red" if h.ecu_mode != "NORMAL" else "green"))
        parts.append(f" set {h.ecu_active_set_id} {h.ecu_lap_state or ''}")
    if h.ecu_faults:
        parts.append((" fault " + ",".join(h.ecu_faults), "bold red"))
    parts.append(f"  rx {h.rx_rate_hz:.0f}/s tx {h.tx_rate_hz:.0f}/s")
    rejected = sum(int(h.decode.get(k, 0)) for k in _REJECTIONS)
    bus_errors = h.error_frames + h.tx_errors + h.handler_errors + rejected
    parts.append((f"  bus errors {bus_errors}", "bold red" if bus_errors else ""))
    if h.decode.get("lost_frames"):
        parts.append((f" lost {h.decode['lost_frames']}", "bold red"))
    return Text.assemble(*parts)
