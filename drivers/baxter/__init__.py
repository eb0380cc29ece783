"""Baxter over rosbridge: the v2 protocol client, message builders, board planning, the driver.

* :mod:`drivers.baxter.protocol` — pure builders/parsers of rosbridge v2 frames and of the ROS
  messages the driver speaks (no I/O).
* :mod:`drivers.baxter.rosbridge` — an asyncio rosbridge v2 client on ``websockets`` with
  fragment reassembly and reconnect (re-advertise, re-subscribe, re-latch).
* :mod:`drivers.baxter.planning` — board squares to gripper poses, workspace box.
* :mod:`drivers.baxter.driver` — :class:`~drivers.baxter.driver.BaxterDriver`, the actuator.
"""
