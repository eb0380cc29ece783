"""The replay driver: republishes a recording's events onto the bus.

Timing follows the recorded ``t_ns``: at ``speed = 0`` as fast as possible (on the virtual
clock this reproduces the original timestamps exactly), else ``speed`` × real time. ``kinds``
limits what is republished (e.g. only the sensor-level facts, so handlers re-derive the rest).
Each event is published once the handlers have re-derived every event that was recorded before
it (counted through a bus tap), or once they are idle if they derive less: a driver that
published several events before the handlers ran (a burst at one instant) is replayed the same
way, so what the recorded events caused interleaves with them as it did when recorded.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field

from emobot.errors import UserInputError
from emobot.events import Event
from emobot.plugin import Component, PluginConfig
from emobot.recording.header import RecordingHeader
from emobot.recording.reader import read_recording


class ReplayConfig(PluginConfig):
    path: str
    #: 0: as fast as the clock allows (virtual clock: original timing); else x real time
    speed: float = Field(default=0.0, ge=0.0, le=10000)
    kinds: tuple[str, ...] = ()
    exclude_kinds: tuple[str, ...] = ()


class ReplayDriver(Component[ReplayConfig]):
    """Publish the recorded events of ``path`` in order, keeping their ids and timestamps."""

    Config: ClassVar[type[PluginConfig]] = ReplayConfig
    emits: ClassVar[tuple[type[Event], ...]] = (Event,)
    role = "sensor"
    hardware = False

    async def run(self) -> None:
        cfg = self.config
        recording = read_recording(cfg.path)
        want = frozenset(cfg.kinds)
        skip = frozenset(cfg.exclude_kinds)
        start_clock = self.ctx.clock.now_ns()
        self.published = 0
        self._derived = 0
        self._publishing = False
        # BusStats come from the runtime's own timer, not from the recorded events: not counted.
        uncounted = frozenset({"bus_stats"})

        def count(event: Event) -> None:
            if not self._publishing and event.kind not in uncounted:
                self._derived += 1

        tap = self.ctx.bus.tap(count, name="replay.derived")
        try:
            await self._replay(recording, cfg, want, skip, uncounted, start_clock)
        finally:
            tap.close()
        self.problems = list(recording.problems)

    async def _until_derived(self, target: int) -> None:
        """Let the handlers run until they re-derived ``target`` events, or went idle."""
        bus = self.ctx.bus
        while self._derived < target and not bus.idle():
            await asyncio.sleep(0)

    async def _replay(self, recording: Any, cfg: ReplayConfig, want: frozenset[str],
                      skip: frozenset[str], uncounted: frozenset[str], start_clock: int) -> None:
        clock = self.ctx.clock
        first_t: int | None = None
        derived_before = 0
        for event in recording:
            if (want and event.kind not in want) or event.kind in skip:
                if event.kind not in uncounted:
                    derived_before += 1
                continue
            if first_t is None:
                first_t = event.t_ns
            if clock.virtual and cfg.speed == 0:
                delay_ns = event.t_ns - clock.now_ns()
            elif cfg.speed == 0:
                delay_ns = 0
            else:
                delay_ns = round((event.t_ns - first_t) / cfg.speed) - (
                    clock.now_ns() - start_clock
                )
            if delay_ns > 0:
                await clock.sleep(delay_ns / 1e9)
            # The handlers catch up with what was recorded before this event, no further.
            await self._until_derived(derived_before)
            self._publishing = True
            try:
                self.ctx.bus.publish(event)
            finally:
                self._publishing = False
            self.published += 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_dir() -> Path:
    """:func:`emobot.paths.model_dir` (``$EMOBOT_MODEL_DIR``, else the user cache's ``models``)."""
    from emobot.paths import model_dir as _model_dir

    return _model_dir()


def resolve_models(
    header: RecordingHeader, recording: str | os.PathLike[str]
) -> dict[str, str]:
    """Find every model file the recording's header names, by sha256; ``{config key: path}``.

    Looked for, in order: next to the recording (same file name), in the model directory
    (:func:`model_dir`), at the recorded absolute path, at the path as configured. A file is
    taken only if its sha256 matches the recorded one.

    Raises:
        UserInputError: a model was found nowhere (names the file, its hash and where it looked),
            or the header's ``models`` entry is malformed.
    """
    models = header.get("models") or []
    if not isinstance(models, list):
        raise UserInputError(
            f"{recording}: header 'models' must be a list, got {type(models).__name__}"
        )
    here = Path(recording).resolve().parent
    out: dict[str, str] = {}
    problems: list[str] = []
    for i, m in enumerate(models):
        if not (
            isinstance(m, dict)
            and all(isinstance(m.get(k), str) for k in ("key", "path", "sha256"))
        ):
            raise UserInputError(
                f"{recording}: header models[{i}] needs string key, path and sha256"
            )
        name = Path(m["path"]).name
        candidates = [here / name, model_dir() / name]
        if isinstance(m.get("resolved"), str):
            candidates.append(Path(m["resolved"]))
        candidates.append(Path(m["path"]).expanduser())
        seen: list[str] = []
        for c in dict.fromkeys(candidates):
            seen.append(str(c))
            try:
                if c.is_file() and _sha256(c) == m["sha256"]:
                    out[m["key"]] = str(c)
                    break
            except OSError:
                continue
        else:
            problems.append(f"{recording}: {m['key']} needs {name} with sha256 {m['sha256']}; "
                            f"no matching file in: {', '.join(seen)}")
    if problems:
        raise UserInputError("\n".join(problems))
    return out
