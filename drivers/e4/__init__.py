"""Empatica E4 drivers: the streaming server over TCP (:mod:`.tcp`) and direct BLE (:mod:`.ble`).

Wire formats are pure functions in :mod:`.protocol`; its docstring says which parts are
confirmed from Empatica's documentation, which come from public reverse engineering, and
which still need a device.
"""
