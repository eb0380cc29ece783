"""``emobot board``: print the corner markers, read board photos, calibrate the colours.

* ``emobot board markers -o SHEET.png`` — a printable A4 sheet of the four ArUco markers
  (ids, corners and a 100 mm scale bar to check the print scale).
* ``emobot board read IMAGE... [--json]`` — the position in each photo as the ``pieces`` string
  and a FEN (``B:W21,22:B1,K5``); ``--json`` prints one object per image with per-square
  confidences. Exit 0 when every image gave a confident reading, 1 when some did not.
* ``emobot board calibrate START.png [--kings KINGS.png [--kings-at FEN]] [--config config.toml]``
  — learn the square and piece colours, the men's looks and the markers' actual positions
  (measured from the squares themselves) from a photo of the start position, and with
  ``--kings`` how kings look from a second photo of kings on known squares (default: black
  kings on 1, 12, 14, 23, white kings on 10, 19, 21, 32, nothing else); writes
  ``[interpreters.board_state.calibration]`` into the config file (the rest of the file is kept
  as it is) or prints it.

The reader's settings (markers, calibration, thresholds) come from the
``[interpreters.board_state]`` section of ``--config`` when given.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from emobot.errors import UserInputError

SECTION = "interpreters.board_state"
CAL_TABLE = f"{SECTION}.calibration"


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("board", help="board markers, reading and colour calibration",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bsub = p.add_subparsers(dest="board_command", metavar="ACTION")
    bsub.required = True

    m = bsub.add_parser("markers", help="write a printable sheet of the four corner markers")
    m.add_argument("-o", "--output", required=True, type=Path, help="PNG file to write")
    m.add_argument("--config", type=Path, help="config.toml with an [interpreters.board_state]")
    m.add_argument("--dpi", type=int, default=300, help="print resolution (default 300)")
    m.set_defaults(func=_markers)

    r = bsub.add_parser("read", help="print the position seen in board photos")
    r.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    r.add_argument("--json", action="store_true", help="one JSON object per image")
    r.add_argument("--config", type=Path, help="config.toml with an [interpreters.board_state]")
    r.add_argument("--turn", choices=("B", "W"), default="B",
                   help="side to move written into the FEN (a photo cannot tell; default B)")
    r.set_defaults(func=_read)

    c = bsub.add_parser("calibrate", help="learn board colours from a start-position photo")
    c.add_argument("image", type=Path, metavar="START.png")
    c.add_argument("--kings", type=Path, metavar="KINGS.png",
                   help="a photo of kings on known squares (--kings-at), to learn their look; "
                        "without it kings are men with a king_mark-coloured centre")
    c.add_argument("--kings-at", metavar="FEN", default=None,
                   help="the position in the kings photo, e.g. 'W:WK10,K19,K21,K32:BK1,K12,K14,"
                        "K23' (the default)")
    c.add_argument("--config", type=Path,
                   help="config.toml to update (default: print the section instead)")
    c.set_defaults(func=_calibrate)


# --------------------------------------------------------------------------- helpers


def _reader_config(path: Path | None) -> Any:
    from emobot.perception.board import BoardReaderConfig

    if path is None:
        return BoardReaderConfig()
    from pydantic import ValidationError

    from emobot import config as cfgmod

    loaded = cfgmod.load(path)
    raw = dict(loaded.settings.interpreters.get("board_state", {}))
    fields = {k: v for k, v in raw.items() if k in BoardReaderConfig.model_fields}
    try:
        return BoardReaderConfig.model_validate(fields)
    except ValidationError as err:
        raise UserInputError(cfgmod.format_validation_error(
            err, prefix=SECTION, file=str(path), text=loaded.text)) from None


def _load_image(path: Path) -> Any:
    import cv2

    if not path.is_file():
        raise UserInputError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UserInputError(f"{path}: not an image OpenCV can read")
    if image.dtype != "uint8":
        # 16-bit PNGs and the like: scale to 8 bits rather than refuse a real photo.
        import numpy as np

        image = (image.astype(np.float64) * 255.0 / max(float(image.max()), 1.0)).astype(np.uint8)
    return image


# --------------------------------------------------------------------------- markers


def _markers(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    cfg = _reader_config(args.config)
    if not 72 <= args.dpi <= 1200:
        raise UserInputError(f"--dpi must be within 72..1200, got {args.dpi}")
    out: Path = args.output
    if not out.parent.exists():
        raise UserInputError(f"{out.parent}: directory does not exist")

    dpi: int = args.dpi

    def mm(v: float) -> int:
        return round(v / 25.4 * dpi)

    sheet = np.full((mm(297), mm(210)), 255, np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.marker_dictionary))
    marker_mm = cfg.marker_size_sq * cfg.square_mm
    side = mm(marker_mm)
    names = ("top-left", "top-right", "bottom-right", "bottom-left")
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = args.dpi / 300
    for k, (marker_id, name) in enumerate(zip(cfg.marker_ids, names, strict=True)):
        cx = mm(55 + 100 * (k % 2))
        cy = mm(70 + 110 * (k // 2))
        img = cv2.aruco.generateImageMarker(dictionary, marker_id, side)
        sheet[cy - side // 2:cy - side // 2 + side, cx - side // 2:cx - side // 2 + side] = img
        for j, line in enumerate((f"id {marker_id}: {name} corner",
                                  "top edge towards Black (1-4)")):
            cv2.putText(sheet, line, (cx - mm(40), cy + side // 2 + mm(8 + 7 * j)), font,
                        1.3 * scale, 0, max(1, round(2 * scale)), cv2.LINE_AA)
        # A small arrow on the marker's top side: the side that faces Black's home row.
        tip = (cx, cy - side // 2 - mm(8))
        cv2.arrowedLine(sheet, (cx, cy - side // 2 - mm(2)), tip, 0, max(1, round(3 * scale)),
                        cv2.LINE_AA, tipLength=0.4)
    # Scale bar: 100 mm with 10 mm ticks, to check the printer kept 100 %.
    x0, y0 = mm(55), mm(262)
    cv2.rectangle(sheet, (x0, y0), (x0 + mm(100), y0 + mm(3)), 0, -1)
    for t in range(11):
        x = x0 + mm(10 * t)
        tick = mm(3 if t % 5 == 0 else 1.5)
        cv2.line(sheet, (x, y0 - tick), (x, y0), 0, max(1, round(2 * scale)))
    lines = [f"100 mm (print at 100%)   {cfg.marker_dictionary}, marker side {marker_mm:.1f} mm",
             f"centres {cfg.marker_offset_sq * cfg.square_mm:.1f} mm out from each board corner "
             f"(square {cfg.square_mm:g} mm)"]
    for j, line in enumerate(lines):
        cv2.putText(sheet, line, (x0, y0 + mm(10 + 7 * j)), font, 1.1 * scale, 0,
                    max(1, round(2 * scale)), cv2.LINE_AA)
    if not cv2.imwrite(str(out), sheet):
        raise UserInputError(f"{out}: cannot write the marker sheet (use a .png name)")
    print(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]} px, {args.dpi} dpi, ids "
          f"{', '.join(map(str, cfg.marker_ids))}, marker side {marker_mm:.1f} mm)")
    return 0


# --------------------------------------------------------------------------- read


def _read(args: argparse.Namespace) -> int:
    from emobot.perception.board import BoardImageError, BoardReader

    cfg = _reader_config(args.config)
    for path in args.images:
        if not path.is_file():
            raise UserInputError(f"{path}: no such image file")
    reader = BoardReader(cfg)
    all_ok = True
    for path in args.images:
        image = _load_image(path)
        try:
            reading = reader.read(image)
        except BoardImageError as err:
            raise UserInputError(f"{path}: {err}") from None
        all_ok &= reading.confident
        fen = reading.fen(args.turn)
        if args.json:
            print(json.dumps({
                "image": str(path), "found": reading.found, "confident": reading.confident,
                "method": reading.method, "pieces": reading.pieces, "fen": fen,
                "min_confidence": round(reading.min_confidence, 4),
                "unsure_squares": list(reading.unsure_squares),
                "confidence": {str(i + 1): c for i, c in enumerate(reading.confidence)},
                "markers": list(reading.markers_seen), "detail": reading.detail,
            }))
        elif not reading.found:
            print(f"{path}: no board found ({reading.detail})")
        else:
            note = "" if reading.confident else (
                f"  [NOT CONFIDENT: squares {', '.join(map(str, reading.unsure_squares))}]")
            print(f"{path}: {reading.pieces}  {fen}  ({reading.method}, "
                  f"min confidence {reading.min_confidence:.2f}){note}")
    return 0 if all_ok else 1


# --------------------------------------------------------------------------- calibrate


def _calibrate(args: argparse.Namespace) -> int:
    from emobot.perception.board import BoardImageError, BoardReader

    if args.config is not None and not args.config.is_file():
        raise UserInputError(f"{args.config}: config file not found (omit --config to print "
                             "the section instead)")
    from emobot.perception.board import KINGS_LAYOUT, CalibrationError, fen_to_pieces

    if args.kings_at is not None and args.kings is None:
        raise UserInputError("--kings-at describes the --kings photo: give --kings KINGS.png too")
    layout = KINGS_LAYOUT
    if args.kings_at is not None:
        try:
            layout = fen_to_pieces(args.kings_at)
        except ValueError as err:
            raise UserInputError(f"--kings-at: {err}") from None
    cfg = _reader_config(args.config)
    image = _load_image(args.image)
    kings_image = _load_image(args.kings) if args.kings is not None else None
    try:
        cal = BoardReader(cfg).calibrate(image)
    except BoardImageError as err:
        raise UserInputError(f"{args.image}: {err}") from None
    except CalibrationError as err:
        raise UserInputError(f"{args.image}: {err}") from None
    if kings_image is not None:
        try:
            cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
                kings_image, layout)
        except (BoardImageError, CalibrationError) as err:
            raise UserInputError(f"{args.kings}: {err}") from None
    section = cal.to_toml(CAL_TABLE)
    if args.config is None:
        sys.stdout.write(section)
        return 0
    write_calibration(args.config, section, cal.to_dict())
    print(f"wrote [{CAL_TABLE}] into {args.config}:")
    sys.stdout.write(section)
    return 0


_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(?:#.*)?$")


def _table_name(line: str) -> str | None:
    """The table a header line opens (``[a.b]`` or ``[[a.b]]``), None for other lines."""
    m = _HEADER.match(line)
    if not m:
        return None
    return ".".join(part.strip().strip("\"'") for part in m.group(1).split("."))


def replace_calibration_text(text: str, section: str) -> str:
    """``text`` with its calibration table replaced by ``section`` (TOML), all else kept.

    An existing ``[interpreters.board_state.calibration]`` table and any inline
    ``calibration = ...`` line of ``[interpreters.board_state]`` are removed; the new table goes
    right after the ``[interpreters.board_state]`` table, or at the end (with that header) when
    the file has none.
    """
    kept: list[tuple[str | None, str]] = []
    current: str | None = None
    dropped: list[str] = []  # the old calibration table's lines
    for line in text.splitlines(keepends=True):
        name = _table_name(line)
        if name is not None:
            if current == CAL_TABLE:
                # Comments just above the next header belong to that header: keep them.
                tail: list[str] = []
                while dropped and (not dropped[-1].strip() or dropped[-1].lstrip().startswith("#")):
                    tail.insert(0, dropped.pop())
                kept.extend((name, t) for t in tail)
                dropped = []
            current = name
        if current == CAL_TABLE:
            dropped.append(line)
            continue
        if current == SECTION and name is None and re.match(r"^\s*calibration\s*=", line):
            continue
        kept.append((current, line))
    lines = [line for _, line in kept]
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    block = section if section.endswith("\n") else section + "\n"
    owners = [i for i, (table, _) in enumerate(kept) if table == SECTION]
    if not owners:
        sep = "\n" if lines else ""
        return "".join(lines) + sep + f"[{SECTION}]\n\n" + block
    end = owners[-1] + 1
    # Insert before the blank and comment lines that end the section: such comments
    # introduce the next table.
    while end > owners[0] + 1 and (not lines[end - 1].strip()
                                   or lines[end - 1].lstrip().startswith("#")):
        end -= 1
    rest = lines[end:]
    while rest and not rest[0].strip():
        rest.pop(0)
    return "".join(lines[:end]) + "\n" + block + ("\n" if rest else "") + "".join(rest)


def write_calibration(path: Path, section: str, expected: dict[str, Any]) -> None:
    """Write ``section`` into the config file at ``path`` atomically, checking the result.

    Raises:
        UserInputError: the file cannot be read or written, or the edit would not parse back.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise UserInputError(f"{path}: cannot read: {err.strerror}") from None
    new_text = replace_calibration_text(text, section)
    try:
        parsed = tomllib.loads(new_text)
        got = parsed["interpreters"]["board_state"]["calibration"]
    except (tomllib.TOMLDecodeError, KeyError, TypeError) as err:
        raise UserInputError(
            f"{path}: cannot place the calibration table safely ({err}); add it by hand:\n"
            f"{section}") from None
    if got != expected:
        raise UserInputError(f"{path}: the calibration did not read back as written; "
                             f"add it by hand:\n{section}")
    mode = path.stat().st_mode & 0o777
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(new_text)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise UserInputError(f"{path}: cannot write: {err.strerror}") from None
