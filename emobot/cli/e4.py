"""``emobot e4 decode FILE``: re-decode a raw E4 capture offline.

A capture (``log_raw_packets = true`` in ``[drivers.e4]``) names the driver plugin that wrote it;
that plugin is loaded through its entry point (``emobot`` never imports ``drivers``) and re-decodes
the capture with the options in its header, or with the layouts given here, so a lab can compare
the readings the public sources disagree on after one session with a real wristband.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from emobot import plugin
from emobot.errors import PluginError, UserInputError
from emobot.wirejson import WireFormatError, loads_object


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("e4", help="Empatica E4 tools (re-decode raw captures)")
    e4 = p.add_subparsers(dest="e4_command", metavar="SUBCOMMAND")
    d = e4.add_parser("decode", help="re-decode a raw E4 capture and summarise each stream")
    d.add_argument("file", type=Path, help="a capture written with log_raw_packets = true")
    d.add_argument("--eda-layout", choices=("u24be", "u16be_flag"), help="BLE EDA layout")
    d.add_argument("--temp-layout", choices=("u16le_x8", "u16le_x4"), help="BLE TEMP layout")
    d.add_argument("--bvp-reading", choices=("delta", "level"), help="BLE BVP field reading")
    d.add_argument("--eda-conversion", choices=("reciprocal", "linear"), help="raw → µS function")
    d.add_argument("--eda-numerator", type=float, help="the reciprocal's numerator")
    d.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    d.add_argument(
        "--packets",
        type=Path,
        metavar="OUT",
        help="also write every decoded packet to OUT as JSON lines",
    )
    d.set_defaults(func=_decode)

    def usage(_args: argparse.Namespace) -> int:
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)


def _decode(args: argparse.Namespace) -> int:
    path: Path = args.file
    if path.is_dir():
        raise UserInputError(f"{path} is a folder, not a capture file")
    header = _header(path)
    name = header.get("plugin")
    if not isinstance(name, str) or not name:
        raise UserInputError(f"{path}:1: the capture header names no driver plugin")
    try:
        cls = plugin.load("emobot.drivers", name)
    except PluginError as err:
        raise UserInputError(f"{path}:1: {err}") from None
    decode = getattr(cls, "decode_capture", None)
    if decode is None:
        raise UserInputError(f"{path}:1: plugin {name!r} cannot decode captures")
    overrides = {
        k: v
        for k, v in {
            "eda_layout": args.eda_layout, "temp_layout": args.temp_layout,
            "bvp_reading": args.bvp_reading, "eda_conversion": args.eda_conversion,
            "eda_numerator": args.eda_numerator,
        }.items()
        if v is not None
    }  # fmt: skip
    if overrides and name != "e4_ble":
        raise UserInputError(f"--eda-layout and the like apply to BLE captures, not {name!r}")
    summary: dict[str, Any] = decode(path, overrides)
    packets = summary.pop("packets", [])
    for problem in summary.get("unreadable_lines", []):
        print(problem, file=sys.stderr)
    if args.packets is not None:
        _write_packets(args.packets, packets)
    if args.json:
        print(json.dumps(summary, ensure_ascii=False))
    else:
        _print(summary)
    return 0


def _header(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            first = f.readline(65536)
    except OSError as err:
        raise UserInputError(f"{path}: cannot open the capture ({err.strerror or err})") from None
    try:
        return loads_object(first, max_bytes=65536, what=f"{path}:1")
    except WireFormatError as err:
        raise UserInputError(f"{path}:1: not an E4 capture ({err})") from None


def _write_packets(out: Path, packets: list[Any]) -> None:
    try:
        with out.open("x", encoding="utf-8") as f:
            for pk in packets:
                f.write(json.dumps({
                    "stream": pk.stream, "t0_ns": pk.t0_ns, "rate_hz": pk.rate_hz,
                    "device_t0_s": pk.device_t0_s, "seq": pk.seq, "gap_before": pk.gap_before,
                    "channels": [list(c) for c in pk.channels],
                }) + "\n")  # fmt: skip
    except FileExistsError:
        raise UserInputError(f"{out} exists; choose another --packets file") from None
    except OSError as err:
        raise UserInputError(f"cannot write {out}: {err.strerror or err}") from None


def _print(summary: dict[str, Any]) -> None:
    print(f"{summary['file']}: {summary['records']} record(s) from {summary['plugin']}")
    print("options: " + ", ".join(f"{k}={v}" for k, v in summary["options"].items()))
    for stream, s in summary["streams"].items():
        print(
            f"  {stream:4} packets {s['packets']:6}  samples {s['samples']:7}  "
            f"refused {s['refused']:5}  undecodable {s['undecodable']:5}  gaps {s['gaps']} "
            f"(lost {s['lost_samples']})  late {s['late']}  duplicates {s['duplicates']}"
        )
        if "min" in s:
            print(f"       min {s['min']}  max {s['max']}  mean {s['mean']}")
        if "seq_steps" in s:
            print(f"       counter steps {s['seq_steps']}")
        for problem in s.get("first_problems", []):
            print(f"       {problem}")
    if summary["battery"]:
        print(f"  battery {summary['battery']}")
