"""``emobot run``: the daemon — or, with the default config, the simulated study."""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

from emobot.cli import run_subjects
from emobot.cli._common import add_config_option, load_config, positive_int
from emobot.clock import Clock, run
from emobot.errors import UserInputError
from emobot.events import (
    Event,
    Fault,
    GameStatus,
    SessionEnded,
    SessionStarted,
    Transition,
)
from emobot.plugin import Component, Context, PluginConfig
from emobot.recording.summary import Row, format_summary, summarize


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="run the daemon (default config: the simulated study)",
        description="With the simulator, the output defaults to "
        "RECORDING_DIR/sim-<policy>-seed<seed>/ (the model's name is added for a learned policy), "
        "so the runs of different policies never share a directory. Running again with the same "
        "configuration regenerates the same recordings; another configuration is refused there.",
    )
    add_config_option(p)
    p.add_argument("--out", type=Path, help="directory for recordings and transitions.csv")
    p.add_argument("--subjects", type=positive_int, help="number of simulated subjects")
    p.add_argument("--seed", type=int, help="master seed of the run")
    p.add_argument("--policy", help="policy plugin (random, table, onnx, mirror, ...)")
    p.add_argument("--policy-model", type=Path, help="ONNX model or Q-table JSON for the policy")
    p.add_argument("--overwrite", action="store_true",
                   help="replace earlier recordings in the output directory (simulation only)")
    p.add_argument("--jobs", "-j", type=positive_int,
                   help="simulated subjects run at once, each in its own process (default: one "
                   "per core; 1: one after another in this process); the files are the same "
                   "for any number")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress display")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="info logs on stderr (default: warnings and errors only)")
    p.add_argument("--console", metavar="[HOST:]PORT",
                   help="serve the operator console (default host 127.0.0.1); the URL with its "
                   "token is printed at start (see docs/console.md)")
    p.add_argument("--wizard", action="store_true",
                   help="Wizard-of-Oz: the operator confirms each action on the console")
    p.set_defaults(func=_run, log_level_default="warning")


class Progress(Component[PluginConfig]):
    """Shows the run's progress and collects what the summary needs.

    On a terminal: one tqdm bar per subject session, in simulated minutes of the session's time
    budget, with the games played. Elsewhere (a pipe, a file, the journal), or with info logs on:
    one plain line per game and per session, so that progress never drowns in log lines.
    """

    consumes: ClassVar[tuple[type[Event], ...]] = (
        SessionStarted, SessionEnded, GameStatus, Transition, Fault,
    )
    overflow = "drop_oldest"
    queue_size = 100_000

    def __init__(
        self,
        ctx: Context,
        *,
        quiet: bool,
        bars: bool = False,
        subjects: int | None = None,
        games: int | None = None,
        budget_s: float | None = None,
        first_index: int = 0,
        lane: int | None = None,
        origin_ns: int = 0,
    ) -> None:
        super().__init__(Component.Config(), ctx)
        self.quiet = quiet
        self.first_index = first_index
        #: a parallel run's bar line (tqdm's ``position``): its bar is drawn there while it
        #: runs and written above the running bars when it is done
        self.lane = lane
        self.origin_ns = origin_ns
        self.use_bars = bars and not quiet
        self.n_subjects = subjects
        self.games = games
        self.budget_s = budget_s
        self.rows: list[Row] = []
        self.started: dict[str, int] = {}
        self.durations_s: dict[str, float] = {}
        self.games_over: dict[str, int] = {}
        self.current: str | None = None
        self.faults = 0
        self._bar: Any = None

    def _say(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)

    def _min(self, t_ns: int) -> str:
        """Clock minutes since the run's origin (a split run's subject: its slot's start)."""
        return f"{(t_ns - self.origin_ns) / 6e10:7.1f} min"

    def _games_text(self, s: str) -> str:
        n = self.games_over.get(s, 0)
        return f"{n}/{self.games}" if self.games else str(n)

    def _open_bar(self, s: str) -> None:
        from tqdm import tqdm

        i = self.first_index + len(self.started)
        of = f"/{self.n_subjects}" if self.n_subjects else ""
        self._bar = tqdm(
            total=round(self.budget_s / 60, 1) if self.budget_s else None,
            desc=f"subject {i}{of} {s}", unit="sim min", file=sys.stderr,
            leave=self.lane is None, position=self.lane,
            dynamic_ncols=True, bar_format="{desc}: {percentage:3.0f}%|{bar}| "
            "{n:.1f}/{total:.1f} sim min{postfix} [{elapsed}]" if self.budget_s else None,
        )
        self._bar.set_postfix_str(f"games {self._games_text(s)}", refresh=False)

    def _advance(self, s: str, t_ns: int) -> None:
        if self._bar is None:
            return
        minutes = (t_ns - self.started.get(s, t_ns)) / 6e10
        if self._bar.total is not None:
            minutes = min(minutes, self._bar.total)
        self._bar.n = round(minutes, 2)
        self._bar.set_postfix_str(f"games {self._games_text(s)}")  # refreshes (rate-limited)

    def _close_bar(self, s: str) -> None:
        if self._bar is not None:
            self._bar.total = self._bar.n  # a session may end before its time budget
            self._bar.set_postfix_str(
                f"games {self._games_text(s)}, {sum(r.subject == s for r in self.rows)} steps"
            )
            if self.lane is None:
                self._bar.close()
            else:
                from tqdm import tqdm

                done = str(self._bar)
                self._bar.close()
                tqdm.write(done, file=sys.stderr)
            self._bar = None

    async def handle(self, event: Event) -> None:
        match event:
            case SessionStarted(subject=s, t_ns=t):
                self.started[s] = t
                self.current = s
                if self.use_bars:
                    self._open_bar(s)
                else:
                    self._say(f"[{self._min(t)}] session {s} started")
            case SessionEnded(subject=s, t_ns=t, reason=why):
                self.durations_s[s] = (t - self.started.get(s, t)) / 1e9
                n = sum(r.subject == s for r in self.rows)
                if self.use_bars:
                    self._advance(s, t)
                    self._close_bar(s)
                else:
                    self._say(
                        f"[{self._min(t)}] session {s} ended ({why}): "
                        f"{self._games_text(s)} games, {n} steps, "
                        f"{self.durations_s[s] / 60:.1f} min"
                    )
            case GameStatus(over=True, game_id=g, result=res, t_ns=t, ply=ply):
                s = self.current or ""
                self.games_over[s] = self.games_over.get(s, 0) + 1
                if self.use_bars:
                    self._advance(s, t)
                else:
                    self._say(f"[{self._min(t)}]   {s} game {g} over: {res} after {ply} plies")
            case Transition() as tr:
                self.rows.append(Row(tr.subject, tr.game_id, tr.step, tr.state, tr.action,
                                     tr.reward, tr.next_state, tr.terminal))
                if self.use_bars:
                    self._advance(tr.subject, tr.t_ns)
            case Fault():
                self.faults += 1

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _run(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.policy:
        overrides["policy.policy"] = args.policy
    if args.policy_model:
        overrides["policy.model"] = str(args.policy_model)
        overrides.setdefault(
            "policy.policy", "onnx" if args.policy_model.suffix == ".onnx" else "table"
        )
    if args.console:
        host, port = parse_console_address(args.console)
        overrides["console.host"], overrides["console.port"] = host, port
        overrides["console.enabled"] = True
    if args.wizard:
        if not args.console:
            raise UserInputError("--wizard needs --console (the operator decides there)")
        overrides["policy.wizard"] = True
    loaded = load_config(args, overrides)
    policy_section = loaded.raw.get("policy")
    if (args.policy in ("onnx", "table") and not args.policy_model
            and not (isinstance(policy_section, dict) and "model" in policy_section)):
        raise UserInputError(f"--policy {args.policy} needs --policy-model FILE "
                             f"({'an ONNX model' if args.policy == 'onnx' else 'a Q-table JSON'})")
    sim = loaded.settings.drivers.get("sim")
    is_sim = sim is not None and sim.get("enabled", True) is not False
    if args.subjects is not None:
        if not is_sim:
            raise UserInputError("--subjects needs the simulator ([drivers.sim]) in the config")
        if args.subjects < 1:
            raise UserInputError("--subjects must be >= 1")
        overrides["drivers.sim.subjects"] = args.subjects
    out = args.out
    derived = out is None and is_sim
    if derived:
        out = Path(loaded.settings.recording.dir) / default_out_name(loaded.settings)
    if out is not None:
        overrides["recording.dir"] = str(out)
    loaded = load_config(args, overrides)
    marker = _run_marker(loaded) if is_sim else None
    if out is not None:
        _prepare_out(Path(out), overwrite=args.overwrite, derived=derived, marker=marker)

    from emobot.runtime import App, prepare

    prepared = prepare(loaded)  # every plugin validated before anything starts
    split = is_sim and out is not None and loaded.settings.clock.mode == "virtual" and not (
        isinstance(loaded.settings.console, dict)
        and loaded.settings.console.get("enabled", True) is not False)
    if args.jobs is not None and not split:
        raise UserInputError("--jobs needs the simulator on the virtual clock and no operator "
                             "console (those runs are one process)")
    if args.jobs is not None and args.jobs > 1 and (outside := _outside(prepared)):
        raise UserInputError(f"--jobs {args.jobs}: the configuration also runs "
                             f"{', '.join(outside)}, which every worker would open at once; "
                             "use --jobs 1 (the subjects one after another)")
    if marker is not None and out is not None:
        _write_marker(Path(out), marker)
    session = loaded.settings.session or {}
    bars = (
        sys.stderr.isatty()
        and not getattr(args, "verbose", False)
        and args.log_level in (None, "warning", "error", "critical")
    )
    if split:
        assert out is not None
        return _run_split(args, loaded, session, prepared, Path(out), bars=bars)
    holder: dict[str, Progress] = {}

    def progress(ctx: Context) -> Progress:
        holder["p"] = Progress(
            ctx, quiet=args.quiet, bars=bars,
            subjects=(loaded.settings.drivers.get("sim") or {}).get("subjects") if is_sim else None,
            games=session.get("games_per_session"), budget_s=session.get("session_budget_s"),
        )
        return holder["p"]

    async def main(clock: Clock) -> int:
        app = App(loaded, clock, prepared=prepared, extra=[("progress", progress)])
        return await app.run()

    try:
        code = run(main, loaded.settings.clock.mode)
    finally:
        if "p" in holder:
            holder["p"].close()
    p = holder.get("p")
    if p is not None and p.rows:
        print(format_summary(summarize(p.rows, p.durations_s)))
        where = Path(loaded.settings.recording.dir)
        print(f"recordings and transitions.csv in {where}/")
    return code


def _outside(prepared: list[Any]) -> list[str]:
    """Components besides the simulator that talk to the outside (an MQTT broker, an LSL
    outlet, another driver): several workers would open them at once, so a split run with
    them goes one subject at a time."""
    return sorted(p.spec.where for p in prepared
                  if (p.spec.group == "emobot.drivers" and p.spec.name != "sim")
                  or (p.spec.group == "emobot.handlers" and p.spec.name == "lsl"))


def _run_split(args: argparse.Namespace, loaded: Any, session_raw: dict[str, Any],
               prepared: list[Any], out: Path, *, bars: bool) -> int:
    """The simulated study, one run per subject (:mod:`emobot.cli.run_subjects`)."""
    from emobot.runtime import App

    sim = next(p.config for p in prepared
               if p.spec.group == "emobot.drivers" and p.spec.name == "sim")
    session = next((p.config for p in prepared
                    if p.spec.group == "emobot.handlers" and p.spec.name == "session"), None)
    slots = run_subjects.schedule(
        sim.subjects, max_session_s=sim.max_session_s, between_subjects_s=sim.between_subjects_s,
        games_per_session=getattr(session, "games_per_session", None))
    jobs = args.jobs or (1 if _outside(prepared) else run_subjects.default_jobs(len(slots)))
    budget, games = session_raw.get("session_budget_s"), session_raw.get("games_per_session")

    def simulate(slot: run_subjects.Slot, lane: int) -> run_subjects.Outcome:
        holder: dict[str, Any] = {}

        def progress(ctx: Context) -> Progress:
            holder["p"] = shown = Progress(
                ctx, quiet=args.quiet, bars=bars, subjects=len(slots), games=games,
                budget_s=budget, first_index=slot.index, lane=lane if jobs > 1 else None,
                origin_ns=slot.start_ns)
            return shown

        async def main(clock: Clock) -> int:
            holder["clock"] = clock
            holder["app"] = app = App(
                loaded, clock, prepared=prepared, extra=[("progress", progress)],
                run_info={"subject_indices": [slot.index],
                          "resume_ids": {"first_game_id": slot.first_game_id}},
                transitions_path=run_subjects.transitions_part(out, slot),
            )
            return await app.run()

        t0 = time.perf_counter()
        try:
            code = run(main, "virtual", start_ns=slot.start_ns)
        finally:
            if "p" in holder:
                holder["p"].close()
        p, app, clock = holder.get("p"), holder.get("app"), holder.get("clock")
        return run_subjects.Outcome(slot.index, code=code, rows=p.rows if p else [],
                          durations_s=p.durations_s if p else {},
                          stop_reason=app.stop_reason if app else "",
                          simulated_s=(clock.now_ns() - slot.start_ns) / 1e9 if clock else 0.0,
                          wall_s=time.perf_counter() - t0)

    t0 = time.perf_counter()
    outcomes = run_subjects.run_split(slots, simulate, jobs=jobs, out=out)
    wall = time.perf_counter() - t0
    rows = [r for o in outcomes for r in o.rows]
    durations = {k: v for o in outcomes for k, v in o.durations_s.items()}
    if rows:
        print(format_summary(summarize(rows, durations)))
        print(f"recordings and transitions.csv in {out}/")
    if not args.quiet and outcomes:
        sim_s = sum(o.simulated_s for o in outcomes)
        print(f"simulated {sim_s / 60:.1f} min of sessions in {wall:.1f} s "
              f"({sim_s / wall:,.0f}x real time, {jobs} job{'s' if jobs > 1 else ''})",
              file=sys.stderr)
    failed = [o for o in outcomes if o.error is not None]
    for o in failed:
        assert o.error is not None
        print(f"emobot run: subject {sim.pseudonym_prefix}{o.index + 1:02d}: {o.error[1]}",
              file=sys.stderr)
    if failed and all(o.error and o.error[0] == "user" for o in failed):
        return 2
    return max((o.code for o in outcomes), default=0)


def parse_console_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``:8080``, ``8080``, ``0.0.0.0:8080``, ``[::1]:8080``) -> (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise UserInputError(f"--console {text}: expected [HOST:]PORT with a port 0..65535")
    return host, int(port)


def default_out_name(settings: Any) -> str:
    """``sim-<policy>[-<model stem>]-seed<seed>``: one directory per policy, model and seed."""
    pol = settings.policy or {}
    name = str(pol.get("policy") or "random")
    model = pol.get("model")
    if model:
        name += "-" + Path(str(model)).stem
    return _SAFE.sub("_", f"sim-{name}-seed{settings.seed}")


_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")
MARKER = "run.json"


def _run_marker(loaded: Any) -> dict[str, Any]:
    """What decides the simulated recordings: the config (minus output paths), the model bytes."""
    pol = loaded.settings.policy or {}
    model = pol.get("model")
    sha = None
    if model:
        try:
            sha = hashlib.sha256(Path(str(model)).read_bytes()).hexdigest()
        except OSError:
            sha = None  # the policy plugin reports a missing model with its own clear error
    return {"schema": "emobot.run", "config_digest": loaded.digest, "policy_model_sha256": sha}


def _write_marker(out: Path, marker: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True) + "\n")


def _read_marker(out: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((out / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _prepare_out(out: Path, *, overwrite: bool, derived: bool = False,
                 marker: dict[str, Any] | None = None) -> None:
    """Refuse to mix or silently replace recordings.

    An explicit ``--out`` holding recordings needs ``--overwrite``. The derived default directory
    is regenerated only when its recordings came from the same configuration and model (the
    simulator is deterministic for a seed, so the files come out the same and a study trained on
    them still resumes); anything else is refused with what to pass.
    """
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out}: exists and is not a directory")
    old = sorted(out.glob("*.jsonl")) + sorted(out.glob("*.jsonl.gz"))
    old += [out / "transitions.csv"] if (out / "transitions.csv").exists() else []
    old += run_subjects.stale_parts(out)  # what a killed split run left in its parts
    if old and not overwrite:
        if not derived:
            raise UserInputError(f"--out {out}: already holds recordings ({len(old)} files); "
                                 "choose another directory or pass --overwrite")
        before = _read_marker(out)
        if before is None or marker is None or any(before.get(k) != marker.get(k) for k in marker):
            raise UserInputError(
                f"{out}/ already holds recordings made with another configuration, seed or "
                f"policy model ({len(old)} files); pass --out DIR to write a new directory, "
                "or --overwrite to replace them"
            )
        print(f"{out}/: same configuration, seed and model as before: regenerating its recordings",
              file=sys.stderr)
    for f in old:
        f.unlink()
    shutil.rmtree(out / run_subjects.PARTS, ignore_errors=True)
