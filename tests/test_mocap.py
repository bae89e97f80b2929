"""QualisysPoseSource over a real loopback socket, the unmodified qtm-rt client and the fake QTM.

Truths come from the test itself (the pose the fake server is told to stream), from qtm-rt's
own wire definitions, from scipy's rotations and from the paper's eq. 2.
"""

from __future__ import annotations

import asyncio
import inspect
import itertools
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import qtm_rt
import qtm_rt.packet as qp
from qtm_rt.protocol import QTMProtocol
from scipy.spatial.transform import Rotation

from firmware_bridge.estimator import MocapHealth, MonitorSettings, PoseMonitor, PoseTracker
from firmware_bridge.mocap import (
    QTM_DEFAULT_PORT,
    QTM_PROTOCOL_VERSION,
    MocapConfigError,
    MocapConnectError,
    MocapError,
    Pose,
    PoseComponent,
    QualisysPoseSource,
    QualisysSettings,
    SourceStatus,
    UnknownBodyError,
    euler_from_matrix,
    matrix_from_euler,
    matrix_from_qtm_euler,
    qtm_euler_from_matrix,
    quaternion_from_matrix,
)
from firmware_bridge.sim import mock_qtm
from firmware_bridge.sim.mock_qtm import MockQtmServer, ServerMode

G = 9.81
RNG = np.random.default_rng(7)
# Angles away from the pitch singularity (|theta| < 80 deg) so Euler triples are unique.
ANGLES = [
    np.array([RNG.uniform(-math.pi, math.pi), RNG.uniform(-1.4, 1.4), RNG.uniform(-math.pi, math.pi)])
    for _ in range(50)
]


def wait_for(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


class Truth:
    """The pose the fake QTM streams for the body "cf" (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.position = np.array([0.1234, -0.5678, 0.9])  # m
        self.euler = np.array([0.1, -0.2, 2.5])  # rad, (phi, theta, psi)

    def set(self, position: np.ndarray, euler: np.ndarray) -> None:
        with self._lock:
            self.position, self.euler = np.array(position), np.array(euler)

    def __call__(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self.position.copy(), self.euler.copy()


@pytest.fixture
def truth() -> Truth:
    return Truth()


@pytest.fixture
def qtm(truth: Truth) -> Iterator[MockQtmServer]:
    # "cf" is deliberately not the first body: the lookup must use the name, not index 0.
    bodies: dict[str, mock_qtm.PoseFn] = {
        "wand": lambda: (np.array([2.0, 2.0, 0.0]), np.zeros(3)),
        "cf": truth,
        "other": lambda: (np.array([-1.0, 0.0, 0.0]), np.zeros(3)),
    }
    with MockQtmServer(bodies, camera_rate_hz=200.0) as server:
        yield server


def source_for(
    server: MockQtmServer, body: str = "cf", *, connect_timeout_s: float = 3.0, **kwargs: Any
) -> QualisysPoseSource:
    return QualisysPoseSource(
        "127.0.0.1", body, port=server.port, connect_timeout_s=connect_timeout_s, **kwargs
    )


def latest(source: QualisysPoseSource) -> Pose:
    pose = source.latest()
    assert pose is not None
    return pose


# ---- wire constants against qtm-rt 3.1.0 --------------------------------------------------


def test_packet_types_match_qtm_rt() -> None:
    names = {
        "ERROR": "PacketError",
        "COMMAND": "PacketCommand",
        "XML": "PacketXML",
        "DATA": "PacketData",
        "NO_MORE_DATA": "PacketNoMoreData",
        "EVENT": "PacketEvent",
    }
    for member in mock_qtm.PacketType:
        assert qp.QRTPacketType[names[member.name]].value == member
    assert qp.QRTComponentType.Component6d.value == mock_qtm.ComponentType.SIX_D
    assert qp.QRTComponentType.Component6dEuler.value == mock_qtm.ComponentType.SIX_D_EULER
    assert mock_qtm.UNKNOWN_PACKET_TYPE not in {t.value for t in qp.QRTPacketType}


def test_struct_layouts_match_qtm_rt() -> None:
    assert mock_qtm.PACKET_HEADER.format == qp.RTheader.format
    assert mock_qtm.DATA_HEADER.format == qp.RTDataQRTPacket.format
    assert mock_qtm.COMPONENT_HEADER.format == qp.RTComponentData.format
    assert mock_qtm.SIX_D_HEADER.format == qp.RT6DComponent.format.format
    assert mock_qtm.VEC3.format == qp.RT6DBodyPosition.format.format
    assert mock_qtm.VEC3.format == qp.RT6DBodyEuler.format.format
    assert mock_qtm.MATRIX9.format == qp.RT6DBodyRotation.format.format


def test_connect_defaults_match_qtm_rt() -> None:
    parameters = inspect.signature(qtm_rt.connect).parameters
    assert parameters["port"].default == QTM_DEFAULT_PORT
    assert parameters["version"].default == QTM_PROTOCOL_VERSION


def test_greeting_is_the_text_qtm_rt_ignores() -> None:
    """qtm-rt must not take the greeting for the answer to its first command."""
    loop = asyncio.new_event_loop()
    try:
        protocol = QTMProtocol(loop=loop)
        pending = loop.create_future()
        protocol.request_queue.append(pending)
        protocol.data_received(mock_qtm.encode_text(mock_qtm.PacketType.COMMAND, mock_qtm.GREETING))
        assert not pending.done()
        protocol.data_received(mock_qtm.encode_text(mock_qtm.PacketType.COMMAND, "Version set to 1.25"))
        assert pending.result() == b"Version set to 1.25"
    finally:
        loop.close()


def test_encoded_frame_decodes_with_qtm_rt() -> None:
    R = matrix_from_euler(ANGLES[0])
    bodies = [(np.array([1.0, 2.0, 3.0]), np.eye(3)), (np.array([4.0, 5.0, 6.0]), R)]
    packet = mock_qtm.encode_data_packet(
        123456,
        42,
        [
            mock_qtm.encode_component(PoseComponent.ROTATION_MATRIX, bodies),
            mock_qtm.encode_component(PoseComponent.EULER, bodies),
        ],
    )
    size, kind = qp.RTheader.unpack_from(packet)
    assert size == len(packet) and kind == qp.QRTPacketType.PacketData.value
    decoded = qp.QRTPacket(packet[qp.RTheader.size :])
    assert (decoded.timestamp, decoded.framenumber) == (123456, 42)
    info, six_d = decoded.get_6d()
    assert info.body_count == 2
    assert six_d[1][0] == pytest.approx((4.0, 5.0, 6.0))
    # Column-major: element (i, j) is at i + 3 j.
    m = six_d[1][1].matrix
    assert np.array([[m[i + 3 * j] for j in range(3)] for i in range(3)]) == pytest.approx(R, abs=1e-6)
    _, euler = decoded.get_6d_euler()
    assert np.radians(euler[1][1]) == pytest.approx(qtm_euler_from_matrix(R), abs=1e-6)


# ---- rotation conventions ------------------------------------------------------------------


@pytest.mark.parametrize("euler", ANGLES[:10])
def test_attitude_convention_is_eq2(euler: np.ndarray) -> None:
    """R @ e3 scaled by T, minus g e3, is h_psi(u) of eq. 2 written out."""
    phi, theta, psi = euler
    T = 11.0
    h = np.array(
        [
            T * (math.cos(phi) * math.sin(theta) * math.cos(psi) + math.sin(phi) * math.sin(psi)),
            T * (math.cos(phi) * math.sin(theta) * math.sin(psi) - math.sin(phi) * math.cos(psi)),
            -G + T * math.cos(phi) * math.cos(theta),
        ]
    )
    assert T * matrix_from_euler(euler)[:, 2] - np.array([0, 0, G]) == pytest.approx(h)


@pytest.mark.parametrize("euler", ANGLES)
def test_rotations_against_scipy(euler: np.ndarray) -> None:
    phi, theta, psi = euler
    reference = Rotation.from_euler("ZYX", [psi, theta, phi])  # intrinsic z-y'-x''
    R = reference.as_matrix()
    assert matrix_from_euler(euler) == pytest.approx(R)
    assert euler_from_matrix(R) == pytest.approx(euler)
    q = quaternion_from_matrix(R)
    expected = reference.as_quat()  # scipy is (x, y, z, w) too
    assert q == pytest.approx(expected if expected[3] >= 0 else -expected)
    assert q[3] >= 0
    qtm_reference = Rotation.from_euler("XYZ", euler)  # Qualisys standard: local X, Y, Z
    assert matrix_from_qtm_euler(euler) == pytest.approx(qtm_reference.as_matrix())
    assert qtm_euler_from_matrix(qtm_reference.as_matrix()) == pytest.approx(euler)


def test_hidden_body_is_all_nan_in_both_components() -> None:
    nan_body = [(np.full(3, np.nan), np.full((3, 3), np.nan))]
    assert np.all(np.isnan(euler_from_matrix(nan_body[0][1])))
    for component in PoseComponent:
        packet = mock_qtm.encode_data_packet(0, 1, [mock_qtm.encode_component(component, nan_body)])
        decoded = qp.QRTPacket(packet[qp.RTheader.size :])
        _, bodies = decoded.get_6d() if component is PoseComponent.ROTATION_MATRIX else decoded.get_6d_euler()
        position, rotation = bodies[0]
        values = rotation.matrix if component is PoseComponent.ROTATION_MATRIX else rotation
        assert np.all(np.isnan(position)) and np.all(np.isnan(values))


def test_quaternion_near_half_turns() -> None:
    for axis in np.eye(3):
        reference = Rotation.from_rotvec(axis * (math.pi - 1e-9))
        q = quaternion_from_matrix(reference.as_matrix())
        assert abs(q @ reference.as_quat()) == pytest.approx(1.0)


def test_pose_arrays_are_read_only() -> None:
    pose = Pose.from_rotation(np.zeros(3), np.eye(3), source_time_s=0.0, receive_time_s=0.0, frame=0)
    with pytest.raises(ValueError):
        pose.position[0] = 1.0


# ---- the source over a real socket ---------------------------------------------------------


@pytest.mark.parametrize("component", list(PoseComponent))
def test_body_by_name_units_and_attitude(qtm: MockQtmServer, truth: Truth, component: PoseComponent) -> None:
    with source_for(qtm, rate_hz=100.0, component=component) as source:
        assert source.body_names == ["wand", "cf", "other"]
        assert wait_for(lambda: source.frames_received >= 3)
        pose = source.latest()
        assert pose is not None and pose.visible
        # float32 on the wire: 1e-4 mm position, ~1e-6 rad angles.
        assert pose.position == pytest.approx(truth.position, abs=1e-6)
        assert pose.euler == pytest.approx(truth.euler, abs=1e-5)
        phi, theta, psi = truth.euler
        expected_q = Rotation.from_euler("ZYX", [psi, theta, phi]).as_quat()
        assert pose.quaternion is not None
        assert abs(pose.quaternion @ expected_q) == pytest.approx(1.0, abs=1e-6)
    assert source.status is SourceStatus.STOPPED
    assert f"streamframes frequency:100 {component.value}" in qtm.commands
    assert wait_for(lambda: qtm.commands[-1] == "streamframes stop")  # read asynchronously


def test_pose_follows_the_truth_and_frames_advance(qtm: MockQtmServer, truth: Truth) -> None:
    poses: list[Pose] = []
    with source_for(qtm, rate_hz=100.0, on_pose=poses.append) as source:
        assert wait_for(lambda: len(poses) >= 5)
        truth.set(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, -1.0]))
        assert wait_for(lambda: latest(source).position[2] == pytest.approx(3.0))
        assert latest(source).euler[2] == pytest.approx(-1.0, abs=1e-5)
    snapshot = list(poses)
    frames = [p.frame for p in snapshot]
    assert all(b > a for a, b in itertools.pairwise(frames))
    times = [p.source_time_s for p in snapshot]
    assert all(b > a for a, b in itertools.pairwise(times))


def test_tracker_over_the_socket_follows_a_moving_body() -> None:
    """Circle at 0.79 m/s through fake QTM -> qtm-rt -> source -> PoseTracker, read at local time."""
    omega, radius, t0 = math.pi / 2, 0.5, time.monotonic()

    def circle(t: float) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(omega * t), math.sin(omega * t)
        return np.array([radius * c, radius * s, 0.5]), radius * omega * np.array([-s, c, 0.0])

    tracker = PoseTracker()
    bodies: dict[str, mock_qtm.PoseFn] = {"cf": lambda: (circle(time.monotonic() - t0)[0], np.zeros(3))}
    with MockQtmServer(bodies) as server, source_for(server, on_pose=tracker.on_pose):
        time.sleep(1.5)
        now = time.monotonic()
        x, check = tracker.snapshot(now)
    position, velocity = circle(now - t0)
    assert check.health is MocapHealth.OK
    assert x[0::2] == pytest.approx(position, abs=5e-3)
    assert x[1::2] == pytest.approx(velocity, abs=0.05)


def test_unknown_body_lists_the_known_ones(qtm: MockQtmServer) -> None:
    source = source_for(qtm, body="crazyflie")
    with pytest.raises(UnknownBodyError, match=r"'crazyflie'.*'wand', 'cf', 'other'"):
        source.start()
    assert source.status is SourceStatus.STOPPED


def test_hidden_body_is_not_visible(qtm: MockQtmServer) -> None:
    with source_for(qtm) as source:
        assert wait_for(lambda: source.frames_received > 0)
        qtm.set_visible("cf", False)
        assert wait_for(lambda: not latest(source).visible)
        hidden = source.latest()
        assert hidden is not None
        assert np.all(np.isnan(hidden.position)) and hidden.quaternion is None
        qtm.set_visible("cf", True)
        assert wait_for(lambda: latest(source).visible)


def test_stalled_stream_is_detected_stale(qtm: MockQtmServer) -> None:
    monitor = PoseMonitor(MonitorSettings(stale_after_s=0.1))
    with source_for(qtm, on_pose=monitor.observe) as source:
        assert wait_for(lambda: monitor.check(time.monotonic()).health is MocapHealth.OK)
        qtm.mode = ServerMode.STALL
        assert wait_for(lambda: monitor.check(time.monotonic()).health is MocapHealth.STALE)
        check = monitor.check(time.monotonic())
        assert check.frame_age_s > 0.1 and check.outage_s >= check.frame_age_s
        assert source.latest() is not None and source.status is SourceStatus.STREAMING
        qtm.mode = ServerMode.STREAM
        assert wait_for(lambda: monitor.check(time.monotonic()).health is MocapHealth.OK)


def test_garbage_frames_are_skipped_and_stream_resumes(qtm: MockQtmServer) -> None:
    with source_for(qtm) as source:
        assert wait_for(lambda: source.frames_received > 0)
        qtm.mode = ServerMode.GARBAGE_FRAMES
        assert wait_for(lambda: source.malformed_frames >= 6)
        qtm.mode = ServerMode.STREAM
        received = source.frames_received
        assert wait_for(lambda: source.frames_received > received + 3)
        assert source.status is SourceStatus.STREAMING


def test_garbage_bytes_drop_the_connection_without_crashing(qtm: MockQtmServer) -> None:
    monitor = PoseMonitor(MonitorSettings(stale_after_s=0.1))
    source = source_for(qtm, on_pose=monitor.observe)
    with source:
        assert wait_for(lambda: source.frames_received > 0)
        qtm.mode = ServerMode.GARBAGE_BYTES
        assert wait_for(lambda: source.status is SourceStatus.DISCONNECTED)
        assert wait_for(lambda: monitor.check(time.monotonic()).health is MocapHealth.STALE)
        assert source.latest() is not None
        started = time.monotonic()
    assert time.monotonic() - started < 1.0
    assert source.status is SourceStatus.STOPPED


def test_callback_errors_do_not_stop_the_stream(qtm: MockQtmServer) -> None:
    calls: list[int] = []

    def bad_callback(pose: Pose) -> None:
        calls.append(pose.frame)
        raise RuntimeError("boom")

    with source_for(qtm, on_pose=bad_callback):
        assert wait_for(lambda: len(calls) >= 5)


@pytest.mark.parametrize("verb", ["version", "getparameters", "streamframes"])
def test_refused_commands_are_clear_errors(verb: str) -> None:
    bodies: dict[str, mock_qtm.PoseFn] = {"cf": lambda: (np.zeros(3), np.zeros(3))}
    with MockQtmServer(bodies, refuse={verb}) as server:
        source = source_for(server)
        # qtm-rt turns a refused "version" into connect() -> None.
        expected = "refused the connection or RT protocol" if verb == "version" else "refused a command"
        with pytest.raises(MocapError, match=expected):
            source.start()
        assert source.status is SourceStatus.STOPPED


def test_stop_from_the_callback(qtm: MockQtmServer) -> None:
    holder: list[QualisysPoseSource] = []
    stopped = threading.Event()

    def stop_on_first(pose: Pose) -> None:
        holder[0].stop()
        stopped.set()

    source = source_for(qtm, on_pose=stop_on_first)
    holder.append(source)
    source.start()
    assert stopped.wait(2.0)
    assert wait_for(lambda: "streamframes stop" in qtm.commands)
    assert source.status is SourceStatus.STOPPED
    source.stop()  # idempotent


def test_absent_server_is_a_clear_error() -> None:
    with socket.socket() as probe:  # a port with nothing listening
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    source = QualisysPoseSource("127.0.0.1", "cf", port=port, connect_timeout_s=2.0)
    started = time.monotonic()
    with pytest.raises(MocapConnectError, match=f"127.0.0.1:{port} unreachable, or refused"):
        source.start()
    assert time.monotonic() - started < 2.0


def test_mute_server_times_out_with_a_clear_error(qtm: MockQtmServer) -> None:
    qtm.mode = ServerMode.MUTE
    source = source_for(qtm, connect_timeout_s=0.5)
    started = time.monotonic()
    with pytest.raises(MocapConnectError, match=r"did not answer within 0.5 s"):
        source.start()
    assert 0.5 <= time.monotonic() - started < 1.5


def test_achieved_rate_follows_the_request(qtm: MockQtmServer) -> None:
    with source_for(qtm, rate_hz=50.0) as source:
        assert wait_for(lambda: source.frames_received > 0)
        first = source.frames_received
        time.sleep(1.0)
        rate = source.frames_received - first
    assert 40 <= rate <= 55  # 50 Hz requested; loose for a loaded CI machine


@pytest.mark.parametrize(
    "kwargs", [{"port": 0}, {"port": 70000}, {"rate_hz": 0.0}, {"connect_timeout_s": math.nan}, {"body": ""}]
)
def test_settings_are_validated(kwargs: dict[str, object]) -> None:
    arguments: dict[str, object] = {"host": "127.0.0.1", "body": "cf", **kwargs}
    with pytest.raises(MocapConfigError):
        QualisysSettings(**arguments)  # type: ignore[arg-type]


def test_mock_server_arguments_are_validated() -> None:
    with pytest.raises(MocapConfigError):
        MockQtmServer({})
    with pytest.raises(MocapConfigError):
        MockQtmServer({"cf": Truth()}, camera_rate_hz=0.0)
