"""A real mosquitto broker for tests and benchmarks, on a free loopback port.

:class:`Mosquitto` writes a configuration the way a lab would deploy the broker — anonymous
clients refused, a password file made with ``mosquitto_passwd -b``, an ACL file, and
``set_tcp_nodelay true`` (switchable, for the baseline benchmark) — starts ``mosquitto`` on
``127.0.0.1`` and can stop, kill and restart it **on the same port** with its persistence
database kept, which is what a broker-restart test needs.

:class:`LinkProxy` is a loopback TCP forwarder in front of the broker whose links can be cut
at will: the broker then sees a client vanish without a DISCONNECT packet (so it publishes
the client's last will), and the client sees its connection drop.

:func:`mosquitto_fixture` turns both into a pytest fixture::

    broker = mosquitto_fixture(MqttUser("bridge", "pw", ("readwrite emobot/#",)))

    async def test_x(broker: Mosquitto) -> None: ...

Nothing here fakes the broker: it is the real program, so authentication, ACLs, retained
messages, wills and QoS 1 acknowledgements behave exactly as in the lab.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

#: where Debian/Ubuntu's ``apt-get install mosquitto`` puts the broker
_SEARCH = ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto", "/opt/homebrew/sbin/mosquitto")


class MosquittoUnavailable(RuntimeError):
    """The ``mosquitto`` or ``mosquitto_passwd`` program is not installed."""


@dataclass(frozen=True)
class MqttUser:
    """One broker account and its ACL lines (``"read emobot/#"``, ``"readwrite a/b/+"``)."""

    name: str
    password: str
    acl: tuple[str, ...] = ("readwrite #",)


def find_program(name: str) -> str:
    """Absolute path of a mosquitto program.

    Raises:
        MosquittoUnavailable: not on ``PATH`` nor in the usual sbin folders.
    """
    found = shutil.which(name)
    if found:
        return found
    for candidate in _SEARCH:
        path = Path(candidate).with_name(name)
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    raise MosquittoUnavailable(f"{name} not found: install it (apt-get install mosquitto)")


#: Where :func:`free_port` picks from: below Linux's default ephemeral range (32768-60999), from
#: which every port-0 server and every outgoing connection gets its port. A port picked here is
#: therefore not taken by another socket of this or a parallel test worker (pytest-xdist) while
#: a broker restarts on it, and two workers meet on one only by a 1 in 12,000 chance, which
#: :meth:`Mosquitto.start` survives by picking again.
PORT_RANGE = (20_000, 32_000)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody is bound to right now, from :data:`PORT_RANGE` (random)."""
    pick = random.SystemRandom()
    for _ in range(1000):
        port = pick.randrange(*PORT_RANGE)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind((host, port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {PORT_RANGE} on {host}")


class _PortTaken(Exception):
    """The broker could not bind its port (another process holds it)."""


@dataclass
class Mosquitto:
    """A mosquitto process with a generated configuration (see the module docstring).

    Args:
        workdir: where the config, password file, ACL, persistence database and log go.
        users: the accounts; anonymous access is always refused.
        port: the listener port (default: a free one, kept across restarts).
        tcp_nodelay: ``set_tcp_nodelay`` — off only to measure the Nagle baseline.
        persistence: keep retained messages and durable sessions across a restart.
        tls: serve TLS only, with a throwaway CA and a server certificate for 127.0.0.1 and
            localhost made by the ``openssl`` CLI (:attr:`ca_file` is what clients trust).
    """

    workdir: Path
    users: Sequence[MqttUser]
    port: int = 0
    tcp_nodelay: bool = True
    persistence: bool = True
    host: str = "127.0.0.1"
    tls: bool = False
    extra_config: tuple[str, ...] = ()
    _proc: subprocess.Popen[bytes] | None = field(default=None, init=False, repr=False)
    _log_file: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.workdir = Path(self.workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._picked_port = not self.port  # and never started: free to pick another
        if not self.port:
            self.port = free_port(self.host)
        self._binary = find_program("mosquitto")
        self._passwd = find_program("mosquitto_passwd")
        self.config_path = self.workdir / "mosquitto.conf"
        self.log_path = self.workdir / "mosquitto.log"
        self.ca_file: Path | None = None
        if self.tls:
            self.ca_file = make_test_certificates(self.workdir)
        self._write_files()

    # -- configuration

    def _write_files(self) -> None:
        passwd = self.workdir / "passwd"
        acl = self.workdir / "acl"
        passwd.unlink(missing_ok=True)
        for i, user in enumerate(self.users):
            # -c creates the file on the first user; -b takes the password from argv.
            args = [
                self._passwd,
                *(["-c"] if i == 0 else []),
                "-b",
                str(passwd),
                user.name,
                user.password,
            ]
            subprocess.run(args, check=True, capture_output=True, timeout=10)
        if not self.users:
            passwd.write_text("")
        acl_lines: list[str] = []
        for user in self.users:
            acl_lines.append(f"user {user.name}")
            acl_lines.extend(f"topic {rule}" for rule in user.acl)
            acl_lines.append("")
        acl.write_text("\n".join(acl_lines))
        for path in (passwd, acl):
            path.chmod(0o600)
        lines = [
            f"listener {self.port} {self.host}",
            *(
                [
                    f"cafile {self.workdir / 'ca.crt'}",
                    f"certfile {self.workdir / 'server.crt'}",
                    f"keyfile {self.workdir / 'server.key'}",
                ]
                if self.tls
                else []
            ),
            "allow_anonymous false",
            f"password_file {passwd}",
            f"acl_file {acl}",
            f"set_tcp_nodelay {'true' if self.tcp_nodelay else 'false'}",
            f"persistence {'true' if self.persistence else 'false'}",
            f"persistence_location {self.workdir}/",
            "log_dest stderr",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
        ]
        if os.geteuid() == 0:
            # As root mosquitto would switch to the 'mosquitto' user, which cannot read the
            # 0600 files written here; staying root is fine for a throwaway test broker.
            lines.insert(0, "user root")
        lines.extend(self.extra_config)
        self.config_path.write_text("\n".join(lines) + "\n")

    # -- lifecycle

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the broker and wait until it accepts TCP connections.

        ``timeout_s`` is generous: the wait ends as soon as the broker listens. On its first
        start on a port picked by :func:`free_port` that someone took meanwhile, it picks another.

        Raises:
            RuntimeError: it exited or did not listen within ``timeout_s`` (log included).
        """
        if self.running:
            return
        for _ in range(5):
            try:
                self._start(timeout_s)
                self._picked_port = False  # a restart keeps this port
                return
            except _PortTaken:
                if not self._picked_port:
                    raise RuntimeError(
                        f"mosquitto cannot listen on {self.host}:{self.port} (taken):\n"
                        f"{self.log_text()}"
                    ) from None
                self.port = free_port(self.host)
                self._write_files()
        raise RuntimeError(f"mosquitto found no free port:\n{self.log_text()}")

    def _start(self, timeout_s: float) -> None:
        mark = len(self.log_text())
        self._log_file = open(self.log_path, "ab")  # noqa: SIM115 - kept open while it runs
        self._proc = subprocess.Popen(
            [self._binary, "-c", str(self.config_path)],
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (rc := self._proc.poll()) is not None:
                log = self.log_text()
                self._end(signal.SIGKILL, 5.0)
                if "Address already in use" in log[mark:]:
                    raise _PortTaken
                raise RuntimeError(f"mosquitto exited with {rc}:\n{log}")
            # "running" once every listener is bound: a connect alone could reach another
            # process that took the port
            if " running" in self.log_text()[mark:] and self._listening():
                return
            time.sleep(0.01)
        self.kill()
        raise RuntimeError(
            f"mosquitto did not listen on {self.host}:{self.port} in {timeout_s}s:\n"
            f"{self.log_text()}"
        )

    def _listening(self) -> bool:
        # A log line would be nicer, but a connect is what clients will do anyway.
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.settimeout(0.2)
            return sock.connect_ex((self.host, self.port)) == 0

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop gracefully (SIGTERM: the broker saves its persistence database)."""
        self._end(signal.SIGTERM, timeout_s)

    def kill(self) -> None:
        """Stop abruptly (SIGKILL: nothing saved, like a power cut)."""
        self._end(signal.SIGKILL, 5.0)

    def _end(self, sig: signal.Signals, timeout_s: float) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        self._proc = None
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def restart(self, down_s: float = 0.0, timeout_s: float = 30.0) -> None:
        """Stop, stay down ``down_s`` seconds, start again on the same port."""
        self.stop()
        if down_s > 0:
            time.sleep(down_s)
        self.start(timeout_s)

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def __enter__(self) -> Mosquitto:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def make_test_certificates(folder: Path) -> Path:
    """A throwaway CA and a server certificate for 127.0.0.1/localhost (P-256, 2 days).

    Writes ``ca.crt``, ``ca.key``, ``server.crt``, ``server.key`` into ``folder``; returns the CA
    certificate path.

    Raises:
        MosquittoUnavailable: the ``openssl`` program is missing.
    """
    openssl = shutil.which("openssl")
    if openssl is None:
        raise MosquittoUnavailable("openssl not found: install it (apt-get install openssl)")
    folder = Path(folder)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    ext = folder / "server.ext"
    ext.write_text(
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth\n"
        "subjectAltName=IP:127.0.0.1,DNS:localhost\n"
    )
    steps = [
        [openssl, "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt", "-days", "2",
         "-subj", "/CN=emobot test CA", "-addext", "basicConstraints=critical,CA:TRUE",
         "-addext", "keyUsage=critical,keyCertSign,cRLSign"],
        [openssl, "req", *ec, "-keyout", "server.key", "-out", "server.csr",
         "-subj", "/CN=127.0.0.1"],
        [openssl, "x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
         "-CAcreateserial", "-out", "server.crt", "-days", "2", "-extfile", str(ext)],
    ]  # fmt: skip
    for args in steps:
        subprocess.run(args, cwd=folder, check=True, capture_output=True, timeout=30)
    for key in ("ca.key", "server.key"):
        (folder / key).chmod(0o600)
    return folder / "ca.crt"


class LinkProxy:
    """A TCP forwarder ``127.0.0.1:port`` -> ``target`` whose links :meth:`cut` can sever.

    Cutting closes both sides of every open link without any MQTT DISCONNECT, which is how a
    crashed process or a pulled cable looks to the broker and to the client.
    """

    def __init__(self, target_host: str, target_port: int, *, host: str = "127.0.0.1") -> None:
        self.target = (target_host, target_port)
        self.host = host
        self.port = 0
        self.accepting = True
        self._server: asyncio.Server | None = None
        self._links: set[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self.links_made = 0

    async def start(self) -> LinkProxy:
        self._server = await asyncio.start_server(self._accept, self.host, 0)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self.accepting:
            writer.close()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            writer.close()
            return
        for w in (writer, up_writer):
            sock = w.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = (writer, up_writer)
        self._links.add(link)
        self.links_made += 1
        for src, dst in ((reader, up_writer), (up_reader, writer)):
            task = asyncio.create_task(self._pump(src, dst, link), name="linkproxy:pump")
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _pump(
        self,
        src: asyncio.StreamReader,
        dst: asyncio.StreamWriter,
        link: tuple[asyncio.StreamWriter, asyncio.StreamWriter],
    ) -> None:
        try:
            while data := await src.read(65536):
                dst.write(data)
                await dst.drain()
        except (OSError, asyncio.IncompleteReadError):
            pass
        finally:
            self._close(link)

    def _close(self, link: tuple[asyncio.StreamWriter, asyncio.StreamWriter]) -> None:
        self._links.discard(link)
        for w in link:
            sock = w.get_extra_info("socket")
            # An RST-free but abrupt close: shut the socket down before closing the transport.
            with contextlib.suppress(OSError):
                if sock is not None:
                    sock.shutdown(socket.SHUT_RDWR)
            w.close()

    def cut(self) -> int:
        """Sever every open link; returns how many were cut."""
        links = list(self._links)
        for link in links:
            self._close(link)
        return len(links)

    async def close(self) -> None:
        self.cut()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


@contextlib.contextmanager
def running_mosquitto(users: Sequence[MqttUser], **options: Any) -> Iterator[Mosquitto]:
    """A started :class:`Mosquitto` in a temporary folder, stopped and removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="emobot-mosquitto-") as tmp:
        broker = Mosquitto(Path(tmp), users, **options)
        broker.start()
        try:
            yield broker
        finally:
            broker.stop()


def mosquitto_fixture(
    *users: MqttUser,
    scope: Literal["session", "package", "module", "class", "function"] = "function",
    **options: Any,
) -> Callable[..., object]:
    """A pytest fixture yielding a started :class:`Mosquitto` with ``users`` (see module doc)."""
    import pytest

    @pytest.fixture(scope=scope)
    def _fixture() -> Iterator[Mosquitto]:
        with running_mosquitto(users, **options) as broker:
            yield broker

    return _fixture
