"""``emobot doctor``'s check for the MQTT bridge: the broker accepts the ``[mqtt]`` credentials
(and TLS)."""

from __future__ import annotations

import asyncio
import os
import ssl
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from emobot.checks import Outcome, describe_error, fail, ok


async def check_broker(section: Mapping[str, Any], timeout_s: float) -> Outcome:
    """The MQTT broker accepts a connection with the ``[mqtt]`` credentials and TLS."""
    import aiomqtt

    host = str(section.get("host", "localhost"))
    port = int(section.get("port", 1883))
    username = section.get("username")
    password = section.get("password")
    try:
        if section.get("password_file"):
            password = Path(section["password_file"]).read_text(encoding="utf-8").rstrip("\r\n")
        tls = (
            bool(section.get("tls"))
            or bool(section.get("ca_file"))
            or bool(section.get("cert_file"))
        )
        context = None
        if tls:
            context = ssl.create_default_context(cafile=section.get("ca_file"))
            if section.get("cert_file"):
                context.load_cert_chain(section["cert_file"], section.get("key_file"))
            if section.get("tls_insecure"):
                context.check_hostname = False
    except OSError as err:
        return fail(
            f"cannot read a credential/TLS file: {describe_error(err)}",
            "check the paths in [mqtt] and that the service user may read them",
        )
    station = section.get("station", "station1")
    client = aiomqtt.Client(
        host,
        port,
        username=username,
        password=password,
        timeout=timeout_s,
        identifier=f"emobot-doctor-{station}-{os.getpid()}",
        tls_context=context,
    )
    try:
        async with asyncio.timeout(timeout_s + 1):
            async with client:
                pass
    except aiomqtt.MqttCodeError as err:
        if err.rc in (4, 5, 134, 135):
            return fail(
                f"{host}:{port} refused the credentials: {err}",
                "check username and password(_file) in [mqtt] against the broker's password_file "
                "(`mosquitto_passwd -b FILE USER PASS`, then reload mosquitto)",
            )
        return fail(f"{host}:{port} refused the connection: {err}", "see the broker's log")
    except (aiomqtt.MqttError, OSError, TimeoutError) as err:
        return fail(
            f"{host}:{port} unreachable: {describe_error(err)}",
            "is the broker running (`systemctl status mosquitto`)? check host/port, and ca_file "
            "if the broker speaks TLS",
        )
    return ok(f"{host}:{port}{' (TLS)' if tls else ''} accepts {username or 'anonymous'}")
