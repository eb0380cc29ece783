"""Driver figures in one JSON object: rosbridge face publish and IK round trip, MQTT.

Runs ``bench/drivers_baxter.py`` (against the fake rosbridge server on loopback) and
``bench/drivers_mqtt.py`` (through a local mosquitto, TCP_NODELAY on and off). Baseline
measured here without TCP_NODELAY: ~90 ms per QoS 1 round trip; with it on both ends:
~0.4 ms p50 (issue 6).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    assert spec and spec.loader
    spec.loader.exec_module(module)
    return module


def main() -> None:
    out = {}
    for part in ("drivers_baxter", "drivers_mqtt"):
        try:
            out[part.removeprefix("drivers_")] = _load(part).run()
        except Exception as err:
            out[part.removeprefix("drivers_")] = {"error": repr(err)}
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
