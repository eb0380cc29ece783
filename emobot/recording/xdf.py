"""XDF, the file format of LabRecorder: export recordings to it, read emobot's markers from it.

**Writing** is done here by hand: the maintained Python reader (pyxdf) does not write, and the
format is small and fully specified (the XDF 1.0 specification of the Swartz Center, SCCN; the
layout below is what pyxdf 1.17's ``load_xdf`` parses, which the tests use as the oracle):

* the magic ``XDF:``, then chunks ``[NumLengthBytes u8][Length][Tag u16][content]`` where
  ``Length`` (1, 4 or 8 bytes, little-endian) counts the tag and the content;
* tag 1 FileHeader (XML), 2 StreamHeader (``StreamId u32`` + XML ``<info>``), 3 Samples
  (``StreamId u32``, ``[NumSampleBytes u8][NumSamples]``, then per sample
  ``[TimeStampBytes u8 = 8][f64 stamp]`` and the values: little-endian numbers for numeric
  formats, ``[NumLengthBytes u8][Length][UTF-8]`` per channel for strings), 4 ClockOffset
  (``StreamId u32``, collection time f64, offset f64), 6 StreamFooter (``StreamId u32`` + XML).

Time stamps are emobot clock seconds (``t_ns / 1e9``), one clock for every stream of a run, so
the streams of an export line up without clock offsets (each stream still gets a zero offset at
its start and end, as LabRecorder writes them).

**Reading** goes through pyxdf (``pip install emobot[lsl]``): :func:`read_marker_events` returns
the emobot events held by ``emobot-markers`` streams (sample = the event's JSON line), which is
all ``emobot dataset build --from-xdf`` needs.
"""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from emobot import lsl
from emobot.errors import RecordingError, UserInputError
from emobot.events import Event

MAGIC = b"XDF:"
TAG_FILE_HEADER = 1
TAG_STREAM_HEADER = 2
TAG_SAMPLES = 3
TAG_CLOCK_OFFSET = 4
TAG_STREAM_FOOTER = 6

#: LSL channel format -> struct code (little-endian, per the XDF specification)
_NUMERIC = {"float32": "f", "double64": "d", "int8": "b", "int16": "h", "int32": "i", "int64": "q"}
#: samples per Samples chunk (LabRecorder writes chunks of about this size)
CHUNK_SAMPLES = 1024


def _varlen(n: int) -> bytes:
    if n < 256:
        return struct.pack("<BB", 1, n)
    if n < 2**32:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def _chunk(out: BinaryIO, tag: int, content: bytes) -> None:
    out.write(_varlen(len(content) + 2))
    out.write(struct.pack("<H", tag))
    out.write(content)


def _xml(root: str, items: dict[str, Any], desc: ET.Element | None = None) -> bytes:
    el = ET.Element(root)
    for key, value in items.items():
        ET.SubElement(el, key).text = str(value)
    if desc is not None:
        el.append(desc)
    text: bytes = ET.tostring(el, encoding="utf-8", xml_declaration=False)
    return b'<?xml version="1.0"?>' + text


@dataclass
class XdfStream:
    """One stream being written: its header facts and its samples so far."""

    stream_id: int
    spec: lsl.StreamSpec
    source_id: str
    stamps: list[float] = field(default_factory=list)
    samples: list[list[Any]] = field(default_factory=list)

    def header(self) -> bytes:
        desc = ET.Element("desc")
        channels = ET.SubElement(desc, "channels")
        for label in self.spec.channels:
            ch = ET.SubElement(channels, "channel")
            ET.SubElement(ch, "label").text = label
            ET.SubElement(ch, "unit").text = self.spec.unit
            ET.SubElement(ch, "type").text = self.spec.type
        ET.SubElement(desc, "manufacturer").text = "emobot"
        info = _xml(
            "info",
            {
                "name": self.spec.name,
                "type": self.spec.type,
                "channel_count": len(self.spec.channels),
                "nominal_srate": f"{self.spec.rate_hz:g}",
                "channel_format": self.spec.channel_format,
                "source_id": self.source_id,
                "version": "1.1",
                "created_at": repr(self.stamps[0]) if self.stamps else "0",
            },
            desc,
        )
        return struct.pack("<I", self.stream_id) + info

    def sample_chunks(self) -> Iterable[bytes]:
        fmt = self.spec.channel_format
        for start in range(0, len(self.stamps), CHUNK_SAMPLES):
            stamps = self.stamps[start : start + CHUNK_SAMPLES]
            rows = self.samples[start : start + CHUNK_SAMPLES]
            parts = [struct.pack("<I", self.stream_id), _varlen(len(stamps))]
            for ts, row in zip(stamps, rows, strict=True):
                parts.append(struct.pack("<Bd", 8, ts))
                if fmt == "string":
                    for value in row:
                        data = str(value).encode("utf-8")
                        parts.append(_varlen(len(data)))
                        parts.append(data)
                else:
                    code = _NUMERIC[fmt]
                    parts.append(struct.pack("<" + code * len(row), *row))
            yield b"".join(parts)

    def footer(self) -> bytes:
        first = self.stamps[0] if self.stamps else 0.0
        last = self.stamps[-1] if self.stamps else 0.0
        el = ET.Element("info")
        ET.SubElement(el, "first_timestamp").text = repr(first)
        ET.SubElement(el, "last_timestamp").text = repr(last)
        ET.SubElement(el, "sample_count").text = str(len(self.stamps))
        offsets = ET.SubElement(el, "clock_offsets")
        for t in (first, last):
            off = ET.SubElement(offsets, "offset")
            ET.SubElement(off, "time").text = repr(t)
            ET.SubElement(off, "value").text = "0.0"
        text: bytes = ET.tostring(el, encoding="utf-8")
        body = b'<?xml version="1.0"?>' + text
        return struct.pack("<I", self.stream_id) + body


class XdfWriter:
    """Collects emobot events into LSL-shaped streams and writes one XDF file."""

    def __init__(self, *, source_id: str = "emobot") -> None:
        self.source_id = source_id
        self.streams: dict[str, XdfStream] = {}

    def add(self, event: Event) -> None:
        mapped = lsl.samples_of(event)
        if mapped is None:
            return
        key, rows, times_ns = mapped
        stream = self.streams.get(key)
        if stream is None:
            spec = lsl.spec_of(key)
            stream = XdfStream(len(self.streams) + 1, spec, f"{self.source_id}-{spec.name}")
            self.streams[key] = stream
        stream.stamps.extend(t / 1e9 for t in times_ns)
        stream.samples.extend(rows)

    def write(self, path: str | Path) -> Path:
        p = Path(path)
        with p.open("wb") as out:
            out.write(MAGIC)
            _chunk(out, TAG_FILE_HEADER, _xml("info", {"version": "1.0"}))
            for s in self.streams.values():
                _chunk(out, TAG_STREAM_HEADER, s.header())
            for s in self.streams.values():
                for content in s.sample_chunks():
                    _chunk(out, TAG_SAMPLES, content)
            for s in self.streams.values():
                first = s.stamps[0] if s.stamps else 0.0
                last = s.stamps[-1] if s.stamps else 0.0
                for t in (first, last):
                    _chunk(out, TAG_CLOCK_OFFSET, struct.pack("<Idd", s.stream_id, t, 0.0))
                _chunk(out, TAG_STREAM_FOOTER, s.footer())
        return p


def export_recordings(paths: Iterable[str | Path], out: str | Path) -> tuple[Path, dict[str, int]]:
    """Write the streams and markers of recordings to one XDF file; sample counts per stream."""
    from emobot.recording.reader import read_recording

    writer = XdfWriter()
    for path in paths:
        for event in read_recording(path):
            writer.add(event)
    if not writer.streams:
        raise UserInputError("the recordings hold nothing to export (no streams, no markers)")
    written = writer.write(out)
    return written, {s.spec.name: len(s.stamps) for s in writer.streams.values()}


def read_marker_events(path: str | Path) -> list[Event]:
    """The emobot events of every ``emobot-markers`` stream in an XDF file, in time order.

    Raises:
        RecordingError: not an XDF file pyxdf can read, or no emobot marker stream in it.
    """
    try:
        import pyxdf
    except ImportError:  # pragma: no cover - the lsl extra is missing
        raise UserInputError("reading XDF needs pyxdf: pip install 'emobot[lsl]'") from None
    p = Path(path)
    with p.open("rb") as f:
        if f.read(4) != MAGIC:
            raise RecordingError(f"{p}: not an XDF file (no 'XDF:' magic)")
    try:
        streams, _ = pyxdf.load_xdf(str(p), synchronize_clocks=False, dejitter_timestamps=False)
    except Exception as err:  # pyxdf raises bare Exceptions and struct errors on damage
        raise RecordingError(f"{p}: cannot read XDF: {err}") from None
    found = False
    events: list[tuple[float, int, Event]] = []
    for stream in streams:
        info = stream.get("info", {})
        name = (info.get("name") or [""])[0]
        if name != lsl.MARKER_STREAM:
            continue
        found = True
        for i, (sample, ts) in enumerate(
            zip(stream["time_series"], stream["time_stamps"], strict=False)
        ):
            event = lsl.decode_marker(sample[0]) if sample else None
            if event is not None:
                events.append((float(ts), i, event))
    if not found:
        raise RecordingError(f"{p}: no '{lsl.MARKER_STREAM}' stream in this XDF file")
    events.sort(key=lambda x: (x[0], x[1]))
    return [e for _, _, e in events]
