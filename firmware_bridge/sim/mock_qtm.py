"""A fake QTM real-time server on loopback, for tests and for flying without a lab.

The unmodified qtm-rt client connects to it over TCP (port chosen by the OS) and receives the
poses of simulated rigid bodies, in QTM's units (mm, degrees) and conventions (see
:mod:`firmware_bridge.mocap`). Each body's pose comes from a callable
``() -> (position m (3,), euler rad (3,) as (phi, theta, psi) of eq. 2)``, e.g. a simulated
plant; it is called on the server's own thread, so it must be thread-safe.

Wire format (little endian; checked against qtm-rt 3.1.0 ``packet.py``/``receiver.py``):

* every packet: :data:`PACKET_HEADER` ``<II`` = (size including the 8 header bytes, type);
  text packets (command, error, XML) end with a NUL byte;
* on connect the server sends the command text :data:`GREETING`;
* data packet: :data:`DATA_HEADER` ``<qII`` = (timestamp us, frame number, component count),
  then per component :data:`COMPONENT_HEADER` ``<II`` = (size including these 8 bytes, type),
  :data:`SIX_D_HEADER` ``<ihh`` = (body count, 2D drop rate, out-of-sync rate), and per body
  :data:`VEC3` position (mm) followed by :data:`MATRIX9` (``6d``, column-major) or
  :data:`VEC3` Euler angles (``6deuler``, degrees, Qualisys standard);
* ``streamframes`` has no reply: the first data packet acknowledges it.

Commands answered: ``version``, ``qtmversion``, ``byteorder``, ``getparameters`` (6d),
``streamframes allframes|frequency:N|frequencydivisor:N 6d|6deuler ...`` and
``streamframes stop``; anything else gets an error packet. :class:`ServerMode` makes the
server stall, go mute or send garbage, to exercise the client's failure handling.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping, Sequence
from enum import Enum, IntEnum
from types import TracebackType
from typing import Self
from xml.sax.saxutils import escape

import numpy as np

from firmware_bridge.errors import MockQtmError
from firmware_bridge.mocap import (
    MICROSECONDS_PER_SECOND,
    MM_PER_M,
    QTM_MATRIX_ORDER,
    MocapConfigError,
    PoseComponent,
    matrix_from_euler,
    qtm_euler_from_matrix,
)

LOG = logging.getLogger(__name__)

PoseFn = Callable[[], tuple[np.ndarray, np.ndarray]]
"""A body's pose now: (position m (3,), euler rad (3,) as (phi, theta, psi) of eq. 2)."""


class PacketType(IntEnum):
    """QTM RT packet types (qtm-rt ``QRTPacketType``)."""

    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    EVENT = 6


class ComponentType(IntEnum):
    """QTM data component types this server emits (qtm-rt ``QRTComponentType``)."""

    SIX_D = 5
    SIX_D_EULER = 6


COMPONENT_TYPES = {
    PoseComponent.ROTATION_MATRIX: ComponentType.SIX_D,
    PoseComponent.EULER: ComponentType.SIX_D_EULER,
}
"""Component name on the command line -> component type in a data packet."""

PACKET_HEADER = struct.Struct("<II")
"""(packet size in bytes including this header, :class:`PacketType`)."""

DATA_HEADER = struct.Struct("<qII")
"""(timestamp in microseconds, frame number, component count)."""

COMPONENT_HEADER = struct.Struct("<II")
"""(component size in bytes including this header, :class:`ComponentType`)."""

SIX_D_HEADER = struct.Struct("<ihh")
"""(body count, 2D drop rate, 2D out-of-sync rate) at the start of a 6d/6deuler component."""

VEC3 = struct.Struct("<3f")
"""A body position (mm) or a set of Euler angles (degrees)."""

MATRIX9 = struct.Struct("<9f")
"""A 6d rotation matrix, column-major."""

GREETING = "QTM RT Interface connected"
"""Command text QTM sends as soon as a client connects (qtm-rt ignores it)."""

UNKNOWN_PACKET_TYPE = 77
"""A packet type QTM never sends (qtm-rt raises on it and drops the connection)."""

MOCK_QTM_VERSION = "QTM Version is 2024.2 (flatmpc mock)"


class ServerMode(Enum):
    """What the server does; switch at any time with :attr:`MockQtmServer.mode`."""

    STREAM = "stream"
    """Answer commands and stream frames."""
    STALL = "stall"
    """Answer commands, but send no frames (a frozen QTM)."""
    MUTE = "mute"
    """Accept connections, answer nothing, send nothing."""
    GARBAGE_FRAMES = "garbage-frames"
    """Send well-framed data packets whose content cannot be decoded into poses."""
    GARBAGE_BYTES = "garbage-bytes"
    """Send a packet of unknown type and random bytes that no client can frame."""


def encode_packet(packet_type: PacketType, payload: bytes) -> bytes:
    """One RT packet: header + payload."""
    return PACKET_HEADER.pack(PACKET_HEADER.size + len(payload), packet_type) + payload


def encode_text(packet_type: PacketType, text: str) -> bytes:
    """A NUL-terminated command, error or XML packet."""
    return encode_packet(packet_type, text.encode() + b"\0")


def encode_component(component: PoseComponent, bodies: Sequence[tuple[np.ndarray, np.ndarray]]) -> bytes:
    """A 6d or 6deuler component from (position mm (3,), rotation (3, 3)) per body."""
    parts = [SIX_D_HEADER.pack(len(bodies), 0, 0)]
    for position_mm, R in bodies:
        parts.append(VEC3.pack(*position_mm))
        if component is PoseComponent.ROTATION_MATRIX:
            parts.append(MATRIX9.pack(*np.asarray(R).flatten(order=QTM_MATRIX_ORDER)))
        else:
            parts.append(VEC3.pack(*np.degrees(qtm_euler_from_matrix(R))))
    body = b"".join(parts)
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(body), COMPONENT_TYPES[component]) + body


def encode_data_packet(timestamp_us: int, frame: int, components: Sequence[bytes]) -> bytes:
    """A data packet from already encoded components."""
    return encode_packet(
        PacketType.DATA, DATA_HEADER.pack(timestamp_us, frame, len(components)) + b"".join(components)
    )


def parameters_xml(body_names: Sequence[str]) -> str:
    """The answer to ``getparameters 6d``: one ``The_6D/Body/Name`` per body, in frame order."""
    bodies = "".join(
        f"<Body><Name>{escape(name)}</Name><Enabled>true</Enabled></Body>" for name in body_names
    )
    return (
        f"<QTM_Parameters_Ver_1.25><The_6D><Bodies>{len(body_names)}</Bodies>{bodies}"
        "</The_6D></QTM_Parameters_Ver_1.25>"
    )


class MockQtmServer:
    """Fake QTM RT server on its own thread and asyncio loop.

    Args:
        bodies: body name -> pose callable, in frame order.
        camera_rate_hz: the capture rate: the fastest stream and the frame-number clock, Hz.
        host: interface to listen on (loopback by default).
        port: TCP port; 0 lets the OS choose (read :attr:`port` after :meth:`start`).
        refuse: command verbs (e.g. ``"getparameters"``) answered with an error packet.
        seed: seed of the random garbage.

    Example::

        with MockQtmServer({"cf": lambda: (np.zeros(3), np.zeros(3))}) as qtm:
            QualisysPoseSource("127.0.0.1", "cf", port=qtm.port)
    """

    def __init__(
        self,
        bodies: Mapping[str, PoseFn],
        *,
        camera_rate_hz: float = 100.0,
        host: str = "127.0.0.1",
        port: int = 0,
        refuse: Collection[str] = (),
        seed: int = 0,
    ) -> None:
        if not bodies:
            raise MocapConfigError("the server needs at least one body")
        if not (math.isfinite(camera_rate_hz) and camera_rate_hz > 0):
            raise MocapConfigError(f"camera_rate_hz must be positive, got {camera_rate_hz}")
        self._bodies = dict(bodies)
        self._hidden: set[str] = set()
        self.camera_rate_hz = float(camera_rate_hz)
        self._host = host
        self._requested_port = port
        self._refuse = {verb.lower() for verb in refuse}
        self._port = 0
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._mode = ServerMode.STREAM
        self._commands: list[str] = []
        self._sent: deque[tuple[int, float]] = deque(maxlen=1_000_000)
        self._garbage_index = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._t0 = 0.0
        self._last_frame = -1

    # -- control (any thread) ----------------------------------------------------------------

    @property
    def port(self) -> int:
        """The TCP port clients connect to (valid after :meth:`start`)."""
        return self._port

    @property
    def mode(self) -> ServerMode:
        with self._lock:
            return self._mode

    @mode.setter
    def mode(self, mode: ServerMode) -> None:
        with self._lock:
            self._mode = mode

    def is_visible(self, body: str) -> bool:
        """False while ``body`` is hidden by :meth:`set_visible`."""
        with self._lock:
            return body not in self._hidden

    def set_visible(self, body: str, visible: bool) -> None:
        """Hide (NaN in every frame) or show a body."""
        if body not in self._bodies:
            raise MockQtmError(f"unknown body {body!r}")
        with self._lock:
            if visible:
                self._hidden.discard(body)
            else:
                self._hidden.add(body)

    @property
    def commands(self) -> list[str]:
        """Every command text received so far, in order."""
        with self._lock:
            return list(self._commands)

    def sent_frames(self) -> list[tuple[int, float]]:
        """(frame number, ``time.monotonic()`` just before the write) of every frame sent."""
        with self._lock:
            return list(self._sent)

    def start(self) -> None:
        """Listen; returns once the port is bound."""
        if self._thread is not None:
            raise MockQtmError("server already started")
        started = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self._serve(started, failure))
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, daemon=True, name="mock-qtm")
        self._thread.start()
        if not started.wait(5.0) or failure:
            self.stop()
            raise MockQtmError(
                f"mock QTM could not listen on {self._host}:"
                f"{self._requested_port}: {failure[0] if failure else 'timeout'}"
            )
        LOG.info("mock QTM listening on %s:%d", self._host, self._port)

    def stop(self) -> None:
        """Close every connection and the listening socket; safe to call more than once."""
        loop, thread = self._loop, self._thread
        if thread is None:
            return
        if loop is not None and not loop.is_closed() and self._stop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._stop.set)
        thread.join(5.0)
        self._thread = None
        self._loop = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # -- server thread -----------------------------------------------------------------------

    async def _serve(self, started: threading.Event, failure: list[BaseException]) -> None:
        self._stop = asyncio.Event()
        self._t0 = time.monotonic()
        connections: set[asyncio.Task[None]] = set()

        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.current_task()
            assert task is not None  # always inside a task here
            connections.add(task)
            try:
                await self._client(reader, writer)
            except asyncio.CancelledError:
                pass  # our own shutdown: ending normally keeps Python 3.11's stream callback quiet
            finally:
                connections.discard(task)

        try:
            server = await asyncio.start_server(on_client, self._host, self._requested_port)
        except OSError as exc:
            failure.append(exc)
            started.set()
            return
        self._port = server.sockets[0].getsockname()[1]
        started.set()
        await self._stop.wait()
        server.close()
        for task in list(connections):
            task.cancel()
        await asyncio.gather(*connections, return_exceptions=True)
        await server.wait_closed()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        stream: asyncio.Task[None] | None = None
        try:
            if self.mode is not ServerMode.MUTE:
                writer.write(encode_text(PacketType.COMMAND, GREETING))
            while True:
                size, _ = PACKET_HEADER.unpack(await reader.readexactly(PACKET_HEADER.size))
                payload = await reader.readexactly(max(0, size - PACKET_HEADER.size))
                text = payload.rstrip(b"\0").decode("ascii", "replace").strip()
                with self._lock:
                    self._commands.append(text)
                if self.mode is ServerMode.MUTE:
                    continue
                stream = self._command(text, writer, stream)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            if stream is not None:
                stream.cancel()
            writer.close()

    def _command(
        self, text: str, writer: asyncio.StreamWriter, stream: asyncio.Task[None] | None
    ) -> asyncio.Task[None] | None:
        """Answer one command; returns the connection's (possibly new) streaming task."""
        words = text.lower().split()
        verb, args = (words[0], words[1:]) if words else ("", [])
        if verb in self._refuse:
            writer.write(encode_text(PacketType.ERROR, f"{verb} refused by the mock"))
        elif verb == "version" and args:
            writer.write(encode_text(PacketType.COMMAND, f"Version set to {args[0]}"))
        elif verb == "qtmversion":
            writer.write(encode_text(PacketType.COMMAND, MOCK_QTM_VERSION))
        elif verb == "byteorder":
            writer.write(encode_text(PacketType.COMMAND, "Byte order is little endian"))
        elif verb == "getparameters":
            names = list(self._bodies) if {"6d", "all"} & set(args) else []
            writer.write(encode_text(PacketType.XML, parameters_xml(names)))
        elif verb == "streamframes" and args:
            if stream is not None:
                stream.cancel()
                stream = None
            if args[0] != "stop":
                stream = self._start_stream(args, writer)
        else:
            writer.write(encode_text(PacketType.ERROR, "Parse error"))
        return stream

    def _start_stream(self, args: list[str], writer: asyncio.StreamWriter) -> asyncio.Task[None] | None:
        frames, names = args[0], args[1:]
        try:
            components = [PoseComponent(name) for name in names]
            if not components:
                raise ValueError("no component")
            rate_hz = self._stream_rate(frames)
        except ValueError as exc:
            writer.write(encode_text(PacketType.ERROR, f"Parse error: {exc}"))
            return None
        return asyncio.get_running_loop().create_task(self._stream(writer, rate_hz, components))

    def _stream_rate(self, frames: str) -> float:
        """Frames per second for ``allframes``, ``frequency:N`` or ``frequencydivisor:N``."""
        kind, _, value = frames.partition(":")
        if kind == "allframes":
            return self.camera_rate_hz
        number = float(value)
        if not (math.isfinite(number) and number > 0):
            raise ValueError(f"bad frame rate {frames!r}")
        if kind == "frequency":
            return min(number, self.camera_rate_hz)
        if kind == "frequencydivisor":
            return self.camera_rate_hz / number
        raise ValueError(f"unknown frame selection {frames!r}")

    async def _stream(
        self, writer: asyncio.StreamWriter, rate_hz: float, components: list[PoseComponent]
    ) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / rate_hz
        deadline = loop.time()
        while not writer.is_closing():
            packet, frame = self._next_packet(components)
            if frame is not None:
                with self._lock:
                    self._sent.append((frame, time.monotonic()))
            if packet:
                writer.write(packet)
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:  # fell behind (loaded machine): do not burst to catch up
                deadline = loop.time()
            await asyncio.sleep(max(0.0, delay))

    def _next_frame(self) -> tuple[int, int]:
        """(timestamp us, frame number) of a frame captured now; frame numbers increase."""
        elapsed = time.monotonic() - self._t0
        self._last_frame = max(self._last_frame + 1, int(elapsed * self.camera_rate_hz))
        return int(elapsed * MICROSECONDS_PER_SECOND), self._last_frame

    def _next_packet(self, components: list[PoseComponent]) -> tuple[bytes, int | None]:
        """The bytes to send now and, for a valid frame, its frame number."""
        mode = self.mode
        if mode is ServerMode.STREAM:
            timestamp_us, frame = self._next_frame()
            bodies = [self._body_sample(name) for name in self._bodies]
            return encode_data_packet(
                timestamp_us, frame, [encode_component(c, bodies) for c in components]
            ), frame
        if mode is ServerMode.GARBAGE_FRAMES:
            return self._garbage_frame(components[0]), None
        if mode is ServerMode.GARBAGE_BYTES:
            unknown_type = PACKET_HEADER.pack(PACKET_HEADER.size + 8, UNKNOWN_PACKET_TYPE)
            return unknown_type + bytes(8) + self._rng.bytes(64), None
        return b"", None

    def _body_sample(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position mm (3,), rotation (3, 3)) of a body now; NaN when hidden or failing."""
        with self._lock:
            hidden = name in self._hidden
        if not hidden:
            try:
                position_m, euler = self._bodies[name]()
                return np.asarray(position_m, dtype=float) * MM_PER_M, matrix_from_euler(euler)
            except Exception:
                LOG.exception("pose callable of body %r failed; sending NaN", name)
        return np.full(3, np.nan), np.full((3, 3), np.nan)

    def _garbage_frame(self, component: PoseComponent) -> bytes:
        """Cycle through data packets that frame correctly but do not decode into a pose."""
        timestamp_us, frame = self._next_frame()
        ctype = COMPONENT_TYPES[component]
        self._garbage_index = (self._garbage_index + 1) % 3
        if self._garbage_index == 0:  # claims bodies, carries none
            body = SIX_D_HEADER.pack(len(self._bodies), 0, 0)
            components = [COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(body), ctype) + body]
        elif self._garbage_index == 1:  # negative body count
            body = SIX_D_HEADER.pack(-5, 0, 0)
            components = [COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(body), ctype) + body]
        else:  # the requested component is missing
            components = []
        return encode_data_packet(timestamp_us, frame, components)
