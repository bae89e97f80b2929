"""cflib's side of a Crazyflie link: a CRTP server on loopback UDP, behind cflib's unmodified UDP driver.

:class:`CrtpServer` binds ``127.0.0.1:0`` (the OS picks the port) and serves ``uri``
(``udp://127.0.0.1:PORT``) from one thread. It answers cflib's whole connection sequence (link
source, protocol version, log and param TOCs v2 and v1, memory count, param reads and writes, log
blocks and pings; cflib 0.1.34 ``crtp/``, ``crazyflie/toc.py``, ``log.py``, ``param.py``), and
can go mute (nothing in, nothing out) or send garbage. What the drone does is a subclass's:
:class:`firmware_bridge.sim.mock_crazyflie.MockCrazyflie` adds the firmware.
"""

from __future__ import annotations

import errno
import logging
import math
import random
import select
import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from firmware_bridge.wire import PORT_LINKCTRL, PORT_LOGGING, PORT_MEM, PORT_PARAM, PORT_PLATFORM

logger = logging.getLogger(__name__)

LINK_SOURCE_NAME = b"Bitcraze Crazyflie"
"""What cflib's ``PlatformService`` expects in the link-source reply (port 15 ch 1)."""
MAX_CATCH_UP_S = 0.25
"""Ticks the mock integrates at once to catch up after the OS starved its thread, and its longest
single step beyond them, s (a longer starvation is lost: the drone pauses)."""
MAX_PAYLOAD = 30
"""CRTP payload limit, bytes (cflib ``CRTPPacket.MAX_DATA_SIZE``)."""
LOG_BLOCK_MAX_BYTES = 26
"""Log data bytes per block (cflib ``LogConfig.MAX_LEN``)."""

# log types (cflib LogTocElement.types) -> struct format
_LOG_FORMATS = {1: "<B", 2: "<H", 3: "<I", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
# param types (cflib ParamTocElement.types, low nibble) -> struct format
_PARAM_FORMATS = {0x08: "<B", 0x09: "<H", 0x0A: "<I", 0x00: "<b", 0x01: "<h", 0x02: "<i", 0x06: "<f"}
PARAM_READ_ONLY = 0x40
LOG_U8, LOG_FLOAT, LOG_U16, LOG_I8 = 1, 7, 2, 4
PARAM_U8, PARAM_FLOAT = 0x08, 0x06

# log port commands (cflib log.py), TOC v2 commands (cflib toc.py)
_TOC_ITEM_V1, _TOC_INFO_V1, _TOC_ITEM_V2, _TOC_INFO_V2 = 0, 1, 2, 3
_LOG_CREATE_V1, _LOG_APPEND_V1, _LOG_DELETE, _LOG_START, _LOG_STOP, _LOG_RESET = 0, 1, 2, 3, 4, 5
_LOG_CREATE_V2, _LOG_APPEND_V2 = 6, 7
_MEM_INFO_NBR = 1
_VERSION_GET_PROTOCOL = 0


@dataclass
class Param:
    """One parameter of the TOC: group, name, type byte, value."""

    group: str
    name: str
    ptype: int
    value: float


@dataclass
class LogBlock:
    """One log block cflib created."""

    variables: list[tuple[int, int]]  # (fetch type, toc id)
    period_s: float = 0.0
    next_t: float = 0.0
    started: bool = False


class CrtpServer:
    """The link: use as a context manager or call :meth:`start` and :meth:`close`.

    Subclasses fill ``_params`` and ``_log_toc`` and implement :meth:`_tick` (called every
    ``1 / rate_hz`` s under ``_lock``), and may add ports (:meth:`_handlers`) and react to
    parameter writes (:meth:`_on_param_written`).
    """

    def __init__(self, protocol_version: int, rate_hz: float, garbage_rate_hz: float, seed: int) -> None:
        self.protocol_version = protocol_version
        self.rate_hz = rate_hz
        self.garbage_rate_hz = garbage_rate_hz
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self.uri = f"udp://127.0.0.1:{self._sock.getsockname()[1]}"
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = False
        self._next_tick = time.monotonic()
        self._client: tuple[str, int] | None = None
        self._rng = random.Random(seed)
        self._t0 = time.monotonic()
        self.mute = False
        """When True, the drone neither receives nor answers (out of range)."""
        self.garbage = False
        """When True, the drone sends random datagrams at ``garbage_rate_hz``."""
        self.packets_received = 0
        self._params: list[Param] = []
        self._log_toc: list[tuple[str, int, Callable[[], float]]] = []
        """(complete name, log type, value getter) of each log variable."""
        self._blocks: dict[int, LogBlock] = {}
        self._id_fmt = "<H"

    # --- hooks --------------------------------------------------------------------------
    def _tick(self, dt: float) -> None:
        """One step of the drone, ``dt`` s (under ``_lock``)."""
        raise NotImplementedError

    def _handlers(self) -> dict[int, Callable[[int, bytes], None]]:
        """Handlers ``(channel, payload)`` of the ports the subclass serves."""
        return {}

    def _on_param_written(self, complete_name: str, value: float) -> None:
        """A parameter write was applied (under ``_lock``)."""

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> Self:
        """Start serving in a daemon thread."""
        self._running = True
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the socket."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def now(self) -> float:
        """Mock time, s since creation (the clock of every record)."""
        return time.monotonic() - self._t0

    def param(self, complete_name: str) -> float:
        """The current value of a parameter, e.g. ``"flightmode.stabModeYaw"``."""
        with self._lock:
            return self._param_by_name(complete_name).value

    def wait_for(self, predicate: Callable[[Self], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` every 5 ms until it holds or ``timeout`` s pass."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.005)
        return predicate(self)

    # --- the loop -----------------------------------------------------------------------
    def _run(self) -> None:
        while self._running:
            timeout = max(0.0, self._next_tick - time.monotonic())
            try:
                readable, _, _ = select.select([self._sock], [], [], timeout)
            except (OSError, ValueError):
                return
            if readable:
                self._receive()
            self.catch_up()

    def catch_up(self) -> None:
        """Integrate the drone up to now: the ticks due (at most :data:`MAX_CATCH_UP_S` of them),
        then what the OS starved this thread of beyond them in one step of at most as long (the
        clock is kept). The loop calls it after each wait; an observer calls it before it reads
        the state, so that what a camera sees is where the drone is now, not where it was when
        this thread last ran."""
        dt = 1.0 / self.rate_hz
        with self._lock:
            if not self._running:  # not started, or closed (its socket with it)
                return
            now = time.monotonic()
            for _ in range(math.ceil(MAX_CATCH_UP_S * self.rate_hz)):
                if now < self._next_tick:
                    return
                self._step(dt)
                self._next_tick += dt
            if now > self._next_tick:  # the last tick may already reach past now: no step back
                self._step(min(now - self._next_tick, MAX_CATCH_UP_S))
                self._next_tick = now

    def _step(self, dt: float) -> None:
        self._tick(dt)
        self._send_logs(self.now())
        if self.garbage and self._rng.random() < self.garbage_rate_hz * dt:
            self._send_garbage()

    def _receive(self) -> None:
        try:
            data, addr = self._sock.recvfrom(256)
        except OSError:
            return
        if self.mute or not data:
            return
        self._client = addr
        header, payload = data[0], bytes(data[1:])
        port, channel = (header & 0xF0) >> 4, header & 0x03
        with self._lock:
            self.packets_received += 1
            try:
                self._dispatch(port, channel, payload)
            except (struct.error, IndexError, KeyError, ValueError) as exc:
                logger.debug("crtp: malformed packet on %d:%d: %s", port, channel, exc)

    def _send(self, port: int, channel: int, payload: bytes) -> None:
        if self._client is None or self.mute:
            return
        header = ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)
        try:
            self._sock.sendto(bytes([header]) + payload[:MAX_PAYLOAD], self._client)
        except OSError as exc:
            logger.debug("crtp: send failed: %s", exc)

    def _dispatch(self, port: int, channel: int, payload: bytes) -> None:
        handlers: dict[int, Callable[[int, bytes], None]] = {
            PORT_LINKCTRL: self._on_linkctrl,
            PORT_PLATFORM: self._on_platform,
            PORT_LOGGING: self._on_logging,
            PORT_MEM: self._on_mem,
            PORT_PARAM: self._on_param,
            **self._handlers(),
        }
        handler = handlers.get(port)
        if handler is not None:
            handler(channel, payload)

    # --- connection sequence ------------------------------------------------------------
    def _on_linkctrl(self, channel: int, payload: bytes) -> None:
        if channel == 1:  # link source
            self._send(PORT_LINKCTRL, 1, LINK_SOURCE_NAME.ljust(MAX_PAYLOAD, b"\0"))
        else:  # echo (ping, scan probe)
            self._send(PORT_LINKCTRL, channel, payload)

    def _on_platform(self, channel: int, payload: bytes) -> None:
        if channel == 1 and payload[0] == _VERSION_GET_PROTOCOL:
            self._send(PORT_PLATFORM, 1, bytes([_VERSION_GET_PROTOCOL, self.protocol_version]))

    def _on_mem(self, channel: int, payload: bytes) -> None:
        if channel == 0 and payload[0] == _MEM_INFO_NBR:
            self._send(PORT_MEM, 0, bytes([_MEM_INFO_NBR, 0]))

    @staticmethod
    def _toc_crc(names: list[str]) -> int:
        return zlib.crc32("\n".join(names).encode())

    def _on_toc(self, port: int, payload: bytes, entries: list[tuple[int, str, str]]) -> None:
        """TOC v2 (u16 ids) or v1 (u8 ids, what cflib falls back to when it believes the
        protocol version is below 4); ``entries`` are (type byte, group, name). The version
        the client asks with also sets the id width of later param and log-block packets."""
        cmd = payload[0]
        if cmd in (_TOC_INFO_V1, _TOC_ITEM_V1, _TOC_INFO_V2, _TOC_ITEM_V2):
            self._id_fmt = "<H" if cmd in (_TOC_INFO_V2, _TOC_ITEM_V2) else "<B"
        crc = self._toc_crc([f"{g}.{n}" for _, g, n in entries])
        if cmd in (_TOC_INFO_V1, _TOC_INFO_V2):
            self._send(port, 0, struct.pack(f"<B{self._id_fmt[1]}I", cmd, len(entries), crc))
        elif cmd in (_TOC_ITEM_V1, _TOC_ITEM_V2):
            (index,) = struct.unpack(self._id_fmt, payload[1 : 1 + struct.calcsize(self._id_fmt)])
            if index < len(entries):
                ttype, group, name = entries[index]
                body = bytes([ttype]) + group.encode() + b"\0" + name.encode() + b"\0"
                self._send(port, 0, struct.pack(f"<B{self._id_fmt[1]}", cmd, index) + body)

    # --- parameters ---------------------------------------------------------------------
    def _param_by_name(self, complete_name: str) -> Param:
        for p in self._params:
            if f"{p.group}.{p.name}" == complete_name:
                return p
        raise KeyError(complete_name)

    def _on_param(self, channel: int, payload: bytes) -> None:
        if channel == 0:
            self._on_toc(PORT_PARAM, payload, [(p.ptype, p.group, p.name) for p in self._params])
            return
        n = struct.calcsize(self._id_fmt)
        (ident,) = struct.unpack(self._id_fmt, payload[:n])
        if ident >= len(self._params):
            return
        p = self._params[ident]
        fmt = _PARAM_FORMATS[p.ptype & 0x0F]
        if channel == 1:  # read: v2 [id, status 0, value], v1 [id, value]
            value = p.value if fmt == "<f" else int(p.value)
            status = b"\0" if n == 2 else b""
            self._send(PORT_PARAM, 1, payload[:n] + status + struct.pack(fmt, value))
        elif channel == 2 and not p.ptype & PARAM_READ_ONLY:  # write, echoed
            (p.value,) = struct.unpack(fmt, payload[n : n + struct.calcsize(fmt)])
            self._on_param_written(f"{p.group}.{p.name}", p.value)
            self._send(PORT_PARAM, 2, payload)

    # --- logging ------------------------------------------------------------------------
    def _on_logging(self, channel: int, payload: bytes) -> None:
        if channel == 0:
            entries = [(t, n.split(".")[0], n.split(".")[1]) for n, t, _ in self._log_toc]
            self._on_toc(PORT_LOGGING, payload, entries)
            return
        if channel != 1:
            return
        cmd = payload[0]
        if cmd == _LOG_RESET:
            self._blocks = {}
            self._send(PORT_LOGGING, 1, bytes([_LOG_RESET, 0, 0]))
            return
        blk = payload[1]
        status = 0
        if cmd in (_LOG_CREATE_V1, _LOG_APPEND_V1, _LOG_CREATE_V2, _LOG_APPEND_V2):
            status = self._create_block(cmd, blk, payload[2:])
        elif cmd == _LOG_START:
            block = self._blocks.get(blk)
            if block is None:
                status = errno.ENOENT
            else:
                block.period_s = payload[2] * 0.01
                block.next_t, block.started = self.now(), True
        elif cmd == _LOG_STOP:
            if blk in self._blocks:
                self._blocks[blk].started = False
            else:
                status = errno.ENOENT
        elif cmd == _LOG_DELETE:
            status = 0 if self._blocks.pop(blk, None) is not None else errno.ENOENT
        else:
            status = errno.ENOEXEC
        self._send(PORT_LOGGING, 1, bytes([cmd, blk, status]))

    def _create_block(self, cmd: int, blk: int, spec: bytes) -> int:
        """Create or append (v1: u8 ids, v2: u16 ids); ``spec`` is (type byte, id)*."""
        append = cmd in (_LOG_APPEND_V1, _LOG_APPEND_V2)
        if not append and blk in self._blocks:
            return errno.EEXIST
        if append and blk not in self._blocks:
            return errno.ENOENT
        id_fmt = "<H" if cmd in (_LOG_CREATE_V2, _LOG_APPEND_V2) else "<B"
        step = 1 + struct.calcsize(id_fmt)
        variables = []
        for i in range(0, len(spec) - step + 1, step):
            fetch = spec[i] & 0x0F
            (ident,) = struct.unpack(id_fmt, spec[i + 1 : i + step])
            if ident >= len(self._log_toc) or fetch not in _LOG_FORMATS:
                return errno.ENOENT
            variables.append((fetch, ident))
        old = self._blocks[blk].variables if append else []
        size = sum(struct.calcsize(_LOG_FORMATS[f]) for f, _ in old + variables)
        if size > LOG_BLOCK_MAX_BYTES:
            return errno.E2BIG
        self._blocks[blk] = LogBlock(old + variables)
        return 0

    def _send_logs(self, t: float) -> None:
        for blk, block in self._blocks.items():
            if not block.started or block.period_s <= 0 or t < block.next_t:
                continue
            block.next_t += block.period_s
            if block.next_t < t:
                block.next_t = t + block.period_s
            ms = int(t * 1000) & 0xFFFFFF
            body = bytes([blk]) + struct.pack("<I", ms)[:3]
            for fetch, ident in block.variables:
                fmt = _LOG_FORMATS[fetch]
                value = self._log_toc[ident][2]()
                body += struct.pack(fmt, value if fmt in ("<f", "<e") else int(value))
            self._send(PORT_LOGGING, 2, body)

    def _send_garbage(self) -> None:
        if self._client is None or self.mute:
            return
        n = self._rng.randint(0, MAX_PAYLOAD + 1)
        junk = bytes(self._rng.getrandbits(8) for _ in range(n))
        try:
            self._sock.sendto(junk, self._client)
        except OSError as exc:
            logger.debug("crtp: garbage send failed: %s", exc)
