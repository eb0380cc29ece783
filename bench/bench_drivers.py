"""Driver figures in one JSON object: Baxter joint-command gaps under faces, MQTT, E4.

Runs, each printing its own JSON line that this script combines:

* ``bench/drivers_baxter.py``: a game through the real step machine and the Baxter driver
  against the stalling fake rosbridge server on loopback — the longest gap between joint
  commands reaching the robot and whether each decision's face was shown before its move
  (issue 13), plus scripted face-mid-move cases and the unsequenced baseline;
* ``bench/drivers_mqtt.py``: QoS 0/1 latency through a local mosquitto, TCP_NODELAY on and off
  (baseline measured here without it: ~90 ms per QoS 1 round trip; with it on both ends
  ~0.4 ms p50, issue 6);
* ``bench/drivers_e4.py``: E4 decode throughput and packet events per sample against one
  event per sample (issue 15).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _combine import run_parts


def main() -> None:
    out = run_parts(["drivers_baxter", "drivers_mqtt", "drivers_e4"], "drivers_")
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
