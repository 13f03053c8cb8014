"""Where the simulated hub's bytes go: a pty, a serial device, a TCP port, a file.

Link specs (``--link``):

* ``pty:PATH`` — a pseudo-terminal whose slave side appears at the stable symlink
  ``PATH`` (as udev gives a real hub ``/dev/serial/by-id/...``). The symlink is
  created or replaced (only if it is a symlink; any other file there is an error)
  and points at ``os.ttyname(slave)``. The slave is put in raw mode. The simulator
  keeps its own descriptor of the slave open for the life of the pty, so a reader
  may open, close and reopen ``PATH`` at will (nothing hangs up, nothing blocks),
  and the tty's settings persist between readers. While nobody reads, the kernel
  buffers a few kilobytes and then further bytes are dropped (the master is
  non-blocking), like a UART with no listener: a reader that opens late first sees
  a stale tail and resynchronises at the next 0x00. ``unplug()`` closes the pty and
  removes the symlink (a reader's descriptor then reads EOF / EIO, as when a USB
  adapter is pulled); ``replug()`` opens a new pty, usually with a different
  ``/dev/pts/N``, at the same ``PATH``.
* ``serial:DEVICE`` — a real serial device through pyserial, at ``baudrate``.
  Unplugging cannot be simulated there; the link just stays silent meanwhile.
* ``tcp:PORT`` — a TCP server on 127.0.0.1 only (``PORT`` 0 picks a free one), for
  pyserial's ``socket://127.0.0.1:PORT``. Every connected client gets every byte;
  bytes sent while no client is connected are lost. The run starts when the first
  client connects (:meth:`TcpLink.wait_reader`). Unplug closes the clients and the
  listener; replug listens again on the same port.
* ``file:PATH`` — a capture file, written as fast as possible (no pacing).
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import termios
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import IO

from sim_device.errors import LinkError

#: Schemes accepted by :func:`open_link`.
LINK_SCHEMES = ("pty", "serial", "tcp", "file")


class Link(ABC):
    """One output link. ``description`` is the line the CLI prints (e.g. ``pty: /x``)."""

    #: Pace by the hub clock unless the user asks for ``--fast``.
    realtime_default = True
    #: The runner should model the hub's UART rate on this link (a pty has none).
    models_uart = False

    def __init__(self) -> None:
        self.bytes_written = 0
        self.bytes_dropped = 0

    @property
    @abstractmethod
    def description(self) -> str:
        """``<scheme>: <where>``, printed on stdout when the link is ready."""

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Send bytes; bytes that cannot go out now are dropped and counted."""

    def unplug(self) -> None:  # noqa: B027 - optional hook, no-op by default
        """Make the link disappear (see the module docstring per kind)."""

    def replug(self) -> None:  # noqa: B027 - optional hook, no-op by default
        """Bring the link back after :meth:`unplug`."""

    def wait_reader(self, should_stop: Callable[[], bool]) -> None:  # noqa: B027
        """Block until a reader is attached, where the link can tell (TCP)."""

    @abstractmethod
    def close(self) -> None:
        """Release everything (removes a pty's symlink); idempotent."""

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PtyLink(Link):
    """A pseudo-terminal behind a stable symlink (see the module docstring).

    Raises:
        LinkError: the symlink's directory does not exist, or ``path`` exists and is
            not a symlink.
    """

    models_uart = True

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise LinkError(f"pty:{self.path}: directory {self.path.parent} does not exist")
        if self.path.exists() and not self.path.is_symlink():
            raise LinkError(f"pty:{self.path}: exists and is not a symlink; not replacing it")
        self._master: int | None = None
        self._slave: int | None = None
        self.tty_name = ""
        self._open()

    @property
    def description(self) -> str:
        """See :attr:`Link.description`."""
        return f"pty: {self.path}"

    @property
    def plugged(self) -> bool:
        """True while the pty exists."""
        return self._master is not None

    def _open(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)
            attrs = termios.tcgetattr(slave)
            speed = getattr(termios, "B921600", termios.B115200)
            attrs[4] = attrs[5] = speed  # the nominal hub rate; a pty ignores it
            termios.tcsetattr(slave, termios.TCSANOW, attrs)
            os.set_blocking(master, False)
            name = os.ttyname(slave)
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(name, tmp)
            os.replace(tmp, self.path)
        except OSError as exc:
            os.close(master)
            os.close(slave)
            raise LinkError(f"pty:{self.path}: cannot set up the pty: {exc}") from exc
        self._master, self._slave, self.tty_name = master, slave, name

    def write(self, data: bytes) -> None:
        """See :meth:`Link.write`."""
        if self._master is None:
            self.bytes_dropped += len(data)
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                break  # nobody reads and the tty buffer is full: the rest is lost
            self.bytes_written += n
            view = view[n:]
        self.bytes_dropped += len(view)

    def _teardown(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            if self.path.is_symlink() and os.readlink(self.path) == self.tty_name:
                self.path.unlink()
        for fd in (self._slave, self._master):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def unplug(self) -> None:
        """Close the pty and remove the symlink."""
        if self._master is not None:
            self._teardown()

    def replug(self) -> None:
        """A new pty at the same symlink path."""
        if self._master is None:
            self._open()

    def close(self) -> None:
        """See :meth:`Link.close`."""
        if self._master is not None:
            self._teardown()


class SerialLink(Link):
    """A real serial device via pyserial.

    Raises:
        LinkError: the device cannot be opened.
    """

    def __init__(self, device: str, baudrate: int = 921_600) -> None:
        super().__init__()
        import serial  # imported here: only this link needs pyserial

        self.device = device
        self._serial_mod = serial
        try:
            self._port: serial.Serial | None = serial.Serial(device, baudrate,
                                                             write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise LinkError(f"serial:{device}: cannot open: {exc}") from exc
        self._silent = False

    @property
    def description(self) -> str:
        """See :attr:`Link.description`."""
        return f"serial: {self.device}"

    def write(self, data: bytes) -> None:
        """See :meth:`Link.write`."""
        if self._port is None or self._silent:
            self.bytes_dropped += len(data)
            return
        try:
            n = self._port.write(data) or 0
        except self._serial_mod.SerialTimeoutException:
            n = 0
        except self._serial_mod.SerialException as exc:
            raise LinkError(f"serial:{self.device}: write failed: {exc}") from exc
        self.bytes_written += n
        self.bytes_dropped += len(data) - n

    def unplug(self) -> None:
        """A real device cannot vanish on request: stay silent until :meth:`replug`."""
        self._silent = True

    def replug(self) -> None:
        """Speak again."""
        self._silent = False

    def close(self) -> None:
        """See :meth:`Link.close`."""
        if self._port is not None:
            self._port.close()
            self._port = None


class TcpLink(Link):
    """A TCP server on 127.0.0.1 for ``socket://`` readers (see the module docstring).

    Raises:
        LinkError: the port cannot be bound.
    """

    def __init__(self, port: int) -> None:
        super().__init__()
        if not 0 <= port <= 65535:
            raise LinkError(f"tcp:{port}: port must be 0..65535")
        self._clients: list[socket.socket] = []
        self._server: socket.socket | None = None
        self.port = port
        self._listen()

    def _listen(self) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.1", self.port))
            srv.listen(4)
            srv.setblocking(False)
        except OSError as exc:
            srv.close()
            raise LinkError(f"tcp:{self.port}: cannot listen on 127.0.0.1: {exc}") from exc
        self.port = srv.getsockname()[1]
        self._server = srv

    @property
    def description(self) -> str:
        """See :attr:`Link.description`."""
        return f"tcp: 127.0.0.1:{self.port}"

    @property
    def n_clients(self) -> int:
        """Connected readers."""
        return len(self._clients)

    def _accept(self) -> None:
        srv = self._server
        if srv is None:
            return
        while True:
            try:
                conn, _ = srv.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(True)
            conn.settimeout(1.0)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(conn)

    def wait_reader(self, should_stop: Callable[[], bool]) -> None:
        """Block until the first client connects (or ``should_stop()``)."""
        while not self._clients and not should_stop():
            if self._server is not None:
                select.select([self._server], [], [], 0.05)
            else:
                time.sleep(0.05)
            self._accept()

    def write(self, data: bytes) -> None:
        """See :meth:`Link.write`."""
        self._accept()
        if not self._clients:
            self.bytes_dropped += len(data)
            return
        for conn in list(self._clients):
            try:
                conn.sendall(data)
            except OSError:
                # the reader went away (or stalled for a second): forget it
                self._clients.remove(conn)
                conn.close()
        self.bytes_written += len(data)

    def _drop_all(self) -> None:
        for conn in self._clients:
            conn.close()
        self._clients = []
        if self._server is not None:
            self._server.close()
            self._server = None

    def unplug(self) -> None:
        """Close every client and stop listening."""
        self._drop_all()

    def replug(self) -> None:
        """Listen again on the same port."""
        if self._server is None:
            self._listen()

    def close(self) -> None:
        """See :meth:`Link.close`."""
        self._drop_all()


class FileLink(Link):
    """A capture file (no pacing by default).

    Raises:
        LinkError: the file cannot be created.
    """

    realtime_default = False

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        try:
            self._file: IO[bytes] | None = open(self.path, "wb")  # noqa: SIM115 - kept open
        except OSError as exc:
            raise LinkError(f"file:{self.path}: cannot create: {exc.strerror or exc}") from exc

    @property
    def description(self) -> str:
        """See :attr:`Link.description`."""
        return f"file: {self.path}"

    def write(self, data: bytes) -> None:
        """See :meth:`Link.write`."""
        if self._file is None:
            raise LinkError(f"file:{self.path}: write after close")
        self._file.write(data)
        self.bytes_written += len(data)

    def close(self) -> None:
        """See :meth:`Link.close`."""
        if self._file is not None:
            self._file.close()
            self._file = None


def open_link(spec: str, baudrate: int = 921_600) -> Link:
    """Open a link from its spec (``pty:PATH``, ``serial:DEV``, ``tcp:PORT``, ``file:PATH``).

    Raises:
        LinkError: unknown scheme, empty target, bad port, or the link cannot be opened.
    """
    scheme, sep, target = spec.partition(":")
    if not sep or scheme not in LINK_SCHEMES:
        raise LinkError(
            f"link {spec!r}: expected one of {', '.join(s + ':...' for s in LINK_SCHEMES)}"
        )
    if not target:
        raise LinkError(f"link {spec!r}: nothing after '{scheme}:'")
    if scheme == "pty":
        return PtyLink(target)
    if scheme == "serial":
        return SerialLink(target, baudrate)
    if scheme == "tcp":
        try:
            port = int(target)
        except ValueError:
            raise LinkError(f"link {spec!r}: port {target!r} is not a number") from None
        return TcpLink(port)
    return FileLink(target)
