"""Motion-capture poses: the :class:`PoseSource` interface and its Qualisys implementation.

The paper measures the position of the Crazyflie and its yaw angle ``psi`` (eq. 2, "assumed to
be known by sensor measurement") with a Qualisys system. This module turns a QTM real-time
stream into :class:`Pose` objects in the paper's frame and units.

Frame conventions (the one place they are defined)
--------------------------------------------------
* World frame: the QTM global frame, which the lab calibrates with z up. It is used as the
  paper's ``(x, y, z)`` of eq. 2 unchanged (gravity along -z), so no axis is permuted here.
  A lab whose QTM frame is not z-up must fix the calibration, not this code.
* Body frame: the rigid body's local frame as defined in QTM. Define the Crazyflie body in QTM
  with x forward, y left, z up (the Crazyflie frame) so that roll/pitch/yaw below are the
  Crazyflie's.
* Attitude: ``Pose.euler = (phi, theta, psi)`` rad, the paper's roll, pitch and yaw: the
  body-to-world rotation is ``R = Rz(psi) @ Ry(theta) @ Rx(phi)`` (intrinsic z-y'-x''), the
  convention under which eq. 2's ``h_psi`` is ``T * R @ e3 - g e3``.
* Quaternion: ``Pose.quaternion = (qx, qy, qz, qw)`` of the same rotation, scalar last, as
  cflib's ``send_extpose(x, y, z, qx, qy, qz, qw)`` takes it; ``qw >= 0``.

Units and wire facts (checked against qtm-rt 3.1.0)
---------------------------------------------------
* Positions arrive in millimetres (:data:`MM_PER_M`), Euler angles in degrees.
* Component ``6d`` (the default here) carries the rotation matrix as 9 floats in column-major
  order (:data:`QTM_MATRIX_ORDER`); it does not depend on QTM's Euler-angle setting.
* Component ``6deuler`` carries three angles in QTM's *configurable* Euler definition. This
  module assumes the "Qualisys standard" default: rotations about the local X (roll), then Y
  (pitch), then Z (yaw), i.e. ``R = Rx(a1) @ Ry(a2) @ Rz(a3)``. Prefer ``6d``.
* A body QTM does not see in a frame comes with NaN values: :attr:`Pose.visible` is False.
* ``qtm_rt.connect`` returns None when the TCP connection fails and puts no timeout on its
  own ``version`` exchange: :class:`QualisysPoseSource` bounds the whole opening sequence.
* The ``streamframes`` command gets no reply of its own; qtm-rt treats the first data packet
  as the acknowledgement.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import math
import struct
import threading
import time
import xml.etree.ElementTree as ET
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from types import TracebackType
from typing import Any, Final, Literal, Self

import numpy as np
import qtm_rt

from firmware_bridge.errors import (
    MalformedFrameError,
    MocapConfigError,
    MocapConnectError,
    MocapError,
    UnknownBodyError,
)

LOG = logging.getLogger(__name__)

MM_PER_M = 1000.0
"""QTM positions are in millimetres."""

QTM_DEFAULT_PORT = 22223
"""QTM's little-endian real-time TCP port (qtm-rt's ``connect`` default)."""

QTM_PROTOCOL_VERSION = "1.25"
"""RT protocol version requested with ``version``; qtm-rt 3.1.0's default."""

QTM_MATRIX_ORDER: Final[Literal["F"]] = "F"
"""The 9 floats of a ``6d`` rotation are column-major (numpy order "F"), as Bitcraze's
``qualisys_hl_commander.py`` example reads them."""

BODY_NAME_XPATH = "*/Body/Name"
"""Where ``getparameters 6d`` lists the rigid-body names, in the order bodies appear in a frame."""

MICROSECONDS_PER_SECOND = 1e6
"""QTM frame timestamps are integers in microseconds."""


LOG_EVERY = 100
"""Repeated per-frame failures are logged on the first and then every this many occurrences."""


def _worth_logging(count: int) -> bool:
    return count == 1 or count % LOG_EVERY == 0


class PoseComponent(Enum):
    """The QTM component a source streams (the value is its name on the wire)."""

    ROTATION_MATRIX = "6d"
    EULER = "6deuler"


class SourceStatus(Enum):
    """Life cycle of a :class:`PoseSource`."""

    IDLE = "idle"
    STREAMING = "streaming"
    DISCONNECTED = "disconnected"
    STOPPED = "stopped"


# --------------------------------------------------------------------------------------------
# Rotations: the conversions every pose passes through (conventions in the module docstring).
# --------------------------------------------------------------------------------------------


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _clip_unit(value: float) -> float:
    """Clip to [-1, 1] for asin against rounding; NaN stays NaN (``min``/``max`` would not)."""
    return float(np.clip(value, -1.0, 1.0))


def matrix_from_euler(euler: np.ndarray) -> np.ndarray:
    """Body-to-world rotation ``Rz(psi) Ry(theta) Rx(phi)`` (eq. 2) from ``(phi, theta, psi)`` rad.

    Returns shape (3, 3).
    """
    phi, theta, psi = (float(a) for a in euler)
    return _rz(psi) @ _ry(theta) @ _rx(phi)


def euler_from_matrix(R: np.ndarray) -> np.ndarray:
    """``(phi, theta, psi)`` rad of eq. 2 from a rotation matrix (3, 3); ``theta`` in [-pi/2, pi/2]."""
    theta = math.asin(_clip_unit(-float(R[2, 0])))
    phi = math.atan2(float(R[2, 1]), float(R[2, 2]))
    psi = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return np.array([phi, theta, psi])


def matrix_from_qtm_euler(angles: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) from QTM "Qualisys standard" angles ``(roll, pitch, yaw)`` in rad.

    Local axes, roll about X first, then pitch about Y, then yaw about Z: ``Rx Ry Rz``.
    """
    a1, a2, a3 = (float(a) for a in angles)
    return _rx(a1) @ _ry(a2) @ _rz(a3)


def qtm_euler_from_matrix(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`matrix_from_qtm_euler`: ``(roll, pitch, yaw)`` rad, pitch in [-pi/2, pi/2]."""
    a2 = math.asin(_clip_unit(float(R[0, 2])))
    a1 = math.atan2(-float(R[1, 2]), float(R[2, 2]))
    a3 = math.atan2(-float(R[0, 1]), float(R[0, 0]))
    return np.array([a1, a2, a3])


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(qx, qy, qz, qw)`` of a rotation matrix (3, 3), with ``qw >= 0``."""
    m = np.asarray(R, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


# --------------------------------------------------------------------------------------------
# Poses and the source interface
# --------------------------------------------------------------------------------------------


def _frozen_array(values: Any, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(values, dtype=float).reshape(shape)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Pose:
    """One motion-capture sample of one rigid body (arrays are read-only).

    Attributes:
        position: (3,) m, world frame (module docstring); NaN when not visible.
        euler: (3,) rad, ``(phi, theta, psi)`` of eq. 2; NaN when not visible.
        quaternion: (4,) ``(qx, qy, qz, qw)`` of the same rotation, or None when not visible.
        source_time_s: capture time on the mocap clock, s (QTM: frame timestamp).
        receive_time_s: local ``time.monotonic()`` when the frame reached this process, s.
        frame: the mocap frame number.
        visible: False when the body was not tracked in this frame.
    """

    position: np.ndarray
    euler: np.ndarray
    quaternion: np.ndarray | None
    source_time_s: float
    receive_time_s: float
    frame: int
    visible: bool

    @classmethod
    def from_rotation(
        cls, position_m: np.ndarray, R: np.ndarray, *, source_time_s: float, receive_time_s: float, frame: int
    ) -> Pose:
        """Build a pose from a position (3,) m and rotation (3, 3); NaN anywhere -> not visible."""
        position = np.asarray(position_m, dtype=float)
        rotation = np.asarray(R, dtype=float)
        visible = bool(np.all(np.isfinite(position)) and np.all(np.isfinite(rotation)))
        if not visible:
            return cls(
                position=_frozen_array(np.full(3, np.nan), (3,)),
                euler=_frozen_array(np.full(3, np.nan), (3,)),
                quaternion=None,
                source_time_s=source_time_s,
                receive_time_s=receive_time_s,
                frame=frame,
                visible=False,
            )
        return cls(
            position=_frozen_array(position, (3,)),
            euler=_frozen_array(euler_from_matrix(rotation), (3,)),
            quaternion=_frozen_array(quaternion_from_matrix(rotation), (4,)),
            source_time_s=source_time_s,
            receive_time_s=receive_time_s,
            frame=frame,
            visible=True,
        )


PoseCallback = Callable[[Pose], None]


class PoseSource(ABC):
    """A stream of :class:`Pose` for one body.

    ``latest()`` may be called from any thread. The optional callback runs on the source's own
    thread for every new pose; it must be quick, and an exception in it is logged, not raised.
    Use as a context manager to guarantee :meth:`stop`.
    """

    def __init__(self, on_pose: PoseCallback | None = None) -> None:
        self._lock = threading.Lock()
        self._latest: Pose | None = None
        self._frames = 0
        self._callback_failures = 0
        self._status = SourceStatus.IDLE
        self._on_pose = on_pose

    @abstractmethod
    def start(self) -> None:
        """Connect and start streaming; returns once the first frame arrived or raises."""

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming and release the connection; safe to call more than once."""

    def latest(self) -> Pose | None:
        """The most recent pose (visible or not), or None before the first frame."""
        with self._lock:
            return self._latest

    @property
    def status(self) -> SourceStatus:
        """Where the source is in its life cycle."""
        with self._lock:
            return self._status

    @property
    def frames_received(self) -> int:
        """Number of poses published so far."""
        with self._lock:
            return self._frames

    def _set_status(self, status: SourceStatus) -> None:
        with self._lock:
            self._status = status

    def _publish(self, pose: Pose) -> None:
        with self._lock:
            self._latest = pose
            self._frames += 1
        if self._on_pose is not None:
            try:
                self._on_pose(pose)
            except Exception:
                with self._lock:
                    self._callback_failures += 1
                    count = self._callback_failures
                if _worth_logging(count):
                    LOG.exception("pose callback failed on frame %d (%d failures so far)", pose.frame, count)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


# --------------------------------------------------------------------------------------------
# Qualisys
# --------------------------------------------------------------------------------------------


def body_names_from_parameters(xml_text: bytes | str) -> list[str]:
    """Rigid-body names, in frame order, from the XML answer to ``getparameters 6d``."""
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise MocapError(f"QTM sent unreadable 6d parameters: {exc}") from exc
    return [(node.text or "").strip() for node in root.findall(BODY_NAME_XPATH)]


@dataclass(frozen=True)
class QualisysSettings:
    """How to reach QTM and what to stream.

    Attributes:
        host: QTM computer's address.
        body: rigid-body name as defined in QTM.
        port: QTM's little-endian RT port.
        rate_hz: requested frame rate (``streamframes frequency:N``), Hz, > 0.
        component: ``6d`` (rotation matrix, default) or ``6deuler``.
        connect_timeout_s: bound on connect + parameters + first frame, s, > 0.
        stop_timeout_s: bound on closing the stream and joining the thread, s, > 0.
    """

    host: str
    body: str
    port: int = QTM_DEFAULT_PORT
    rate_hz: float = 100.0
    component: PoseComponent = PoseComponent.ROTATION_MATRIX
    connect_timeout_s: float = 5.0
    stop_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.body:
            raise MocapConfigError("body name must not be empty")
        if not 0 < self.port < 65536:
            raise MocapConfigError(f"port must be in 1..65535, got {self.port}")
        for name in ("rate_hz", "connect_timeout_s", "stop_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise MocapConfigError(f"{name} must be a positive number, got {value}")


@dataclass
class _Session:
    """State owned by the source's asyncio thread."""

    loop: asyncio.AbstractEventLoop
    ready: concurrent.futures.Future[None] = field(default_factory=concurrent.futures.Future)
    stop_requested: asyncio.Event = field(default_factory=asyncio.Event)
    connection: qtm_rt.QRTConnection | None = None


class QualisysPoseSource(PoseSource):
    """Poses of one QTM rigid body, streamed by the unmodified qtm-rt client.

    qtm-rt's asyncio loop runs in a daemon thread owned by this object. Malformed frames are
    counted (:attr:`malformed_frames`) and skipped; if qtm-rt itself gives up on the stream the
    status becomes DISCONNECTED and no new poses arrive (a :class:`~firmware_bridge.estimator.
    PoseMonitor` reports the stream stale). There is no automatic reconnection.

    Example::

        with QualisysPoseSource("192.168.0.10", "cf") as source:
            pose = source.latest()
    """

    def __init__(
        self,
        host: str,
        body: str,
        port: int = QTM_DEFAULT_PORT,
        rate_hz: float = 100.0,
        *,
        component: PoseComponent = PoseComponent.ROTATION_MATRIX,
        connect_timeout_s: float = 5.0,
        stop_timeout_s: float = 2.0,
        on_pose: PoseCallback | None = None,
    ) -> None:
        super().__init__(on_pose)
        self.settings = QualisysSettings(
            host=host,
            body=body,
            port=port,
            rate_hz=rate_hz,
            component=component,
            connect_timeout_s=connect_timeout_s,
            stop_timeout_s=stop_timeout_s,
        )
        self._body_index = -1
        self._body_names: list[str] = []
        self._malformed = 0
        self._session: _Session | None = None
        self._thread: threading.Thread | None = None

    @property
    def body_names(self) -> list[str]:
        """Bodies QTM reported, in frame order (empty before :meth:`start`)."""
        return list(self._body_names)

    @property
    def malformed_frames(self) -> int:
        """Data packets that could not be decoded and were skipped."""
        with self._lock:
            return self._malformed

    def start(self) -> None:
        if self._thread is not None:
            raise MocapError("source already started")
        session = _Session(loop=asyncio.new_event_loop())
        self._session = session
        self._thread = threading.Thread(
            target=self._run, args=(session,), daemon=True, name=f"qtm-{self.settings.body}"
        )
        self._thread.start()
        try:
            # The loop itself enforces connect_timeout_s; the margin only covers thread start.
            session.ready.result(timeout=self.settings.connect_timeout_s + 1.0)
        except concurrent.futures.TimeoutError as exc:
            self.stop()
            raise MocapConnectError(self._where("did not start")) from exc
        except BaseException:
            self.stop()
            raise
        LOG.info(
            "streaming body %r (index %d of %s) from %s",
            self.settings.body,
            self._body_index,
            self._body_names,
            self._where(""),
        )

    def stop(self) -> None:
        session, thread = self._session, self._thread
        if session is None or thread is None:
            return
        loop = session.loop
        if not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # loop closed since the check
                loop.call_soon_threadsafe(self._request_stop, session)
        if threading.current_thread() is not thread:  # else: from the pose callback, no join
            thread.join(self.settings.stop_timeout_s)
            if thread.is_alive():
                LOG.error(
                    "qtm-rt thread did not stop within %.1f s; leaving it (daemon)",
                    self.settings.stop_timeout_s,
                )
        self._session = None
        self._thread = None
        self._set_status(SourceStatus.STOPPED)

    # -- asyncio thread ----------------------------------------------------------------------

    def _where(self, what: str) -> str:
        s = self.settings
        return f"QTM at {s.host}:{s.port} {what}".rstrip()

    @staticmethod
    def _request_stop(session: _Session) -> None:
        session.stop_requested.set()

    def _run(self, session: _Session) -> None:
        loop = session.loop
        asyncio.set_event_loop(loop)
        loop.set_exception_handler(self._on_loop_exception)
        try:
            loop.run_until_complete(self._life_cycle(session))
        finally:
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.close()

    async def _life_cycle(self, session: _Session) -> None:
        try:
            await asyncio.wait_for(self._open(session), self.settings.connect_timeout_s)
        except TimeoutError:
            session.ready.set_exception(
                MocapConnectError(self._where(f"did not answer within {self.settings.connect_timeout_s:g} s"))
            )
        except qtm_rt.QRTCommandException as exc:
            session.ready.set_exception(MocapError(self._where(f"refused a command: {exc}")))
        except Exception as exc:
            session.ready.set_exception(exc)
        else:
            session.ready.set_result(None)
            await session.stop_requested.wait()
        await self._close(session)

    async def _open(self, session: _Session) -> None:
        s = self.settings
        connection = await qtm_rt.connect(
            s.host,
            port=s.port,
            version=QTM_PROTOCOL_VERSION,
            on_disconnect=self._on_disconnect,
            timeout=s.connect_timeout_s,
        )
        if connection is None:
            raise MocapConnectError(
                self._where(
                    f"unreachable, or refused the connection or RT protocol {QTM_PROTOCOL_VERSION} "
                    "(is QTM running with real-time output enabled?)"
                )
            )
        session.connection = connection
        self._body_names = body_names_from_parameters(await connection.get_parameters(["6d"]))
        if s.body not in self._body_names:
            known = ", ".join(repr(n) for n in self._body_names) or "none"
            raise UnknownBodyError(f"body {s.body!r} is not defined in QTM; bodies: {known}")
        self._body_index = self._body_names.index(s.body)
        self._set_status(SourceStatus.STREAMING)
        await connection.stream_frames(
            frames=f"frequency:{s.rate_hz:g}", components=[s.component.value], on_packet=self._on_packet
        )

    async def _close(self, session: _Session) -> None:
        connection = session.connection
        if connection is None or not connection.has_transport():
            return
        self._set_status(SourceStatus.STOPPED)  # the disconnect below is not a loss
        try:
            await connection.stream_frames_stop()
        except qtm_rt.QRTCommandException as exc:
            LOG.warning("could not stop the QTM stream cleanly: %s", exc)
        connection.disconnect()

    def _on_disconnect(self, exc: Exception | None) -> None:
        if self.status is SourceStatus.STREAMING:
            LOG.warning("%s: connection lost (%s)", self._where(""), exc or "closed by peer")
            self._set_status(SourceStatus.DISCONNECTED)

    def _on_loop_exception(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        LOG.error(
            "qtm-rt failed on data from %s: %s (%r)",
            self._where(""),
            context.get("message"),
            context.get("exception"),
        )

    def _on_packet(self, packet: qtm_rt.QRTPacket) -> None:
        receive_time_s = time.monotonic()
        try:
            pose = self._decode(packet, receive_time_s)
        except (MalformedFrameError, struct.error, IndexError, TypeError, ValueError) as exc:
            with self._lock:
                self._malformed += 1
                count = self._malformed
            if _worth_logging(count):
                LOG.warning("skipped malformed QTM frame (%d so far): %s", count, exc)
            return
        self._publish(pose)

    def _decode(self, packet: qtm_rt.QRTPacket, receive_time_s: float) -> Pose:
        """Pose of our body from a data packet (mm -> m, QTM rotation -> eq. 2 convention)."""
        if self.settings.component is PoseComponent.ROTATION_MATRIX:
            result = packet.get_6d()
        else:
            result = packet.get_6d_euler()
        if result is None:
            raise MalformedFrameError(
                f"frame {packet.framenumber} lacks component {self.settings.component.value}"
            )
        _, bodies = result
        position_mm, rotation = bodies[self._body_index]
        if self.settings.component is PoseComponent.ROTATION_MATRIX:
            R = np.reshape(np.array(rotation.matrix, dtype=float), (3, 3), order=QTM_MATRIX_ORDER)
        else:
            R = matrix_from_qtm_euler(np.radians(np.array(rotation, dtype=float)))
        return Pose.from_rotation(
            np.array(position_mm, dtype=float) / MM_PER_M,
            R,
            source_time_s=packet.timestamp / MICROSECONDS_PER_SECOND,
            receive_time_s=receive_time_s,
            frame=int(packet.framenumber),
        )
