"""The Foxglove WebSocket server: a real WebSocket client (protocol foxglove.sdk.v1)
connects over a real socket, subscribes, and receives the session's frames and gyro."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from phonedeblur.cli import build_parser, main
from phonedeblur.foxglove_server import FoxgloveServer, FoxgloveServerError, parse_address
from phonedeblur.live import run_live
from phonedeblur.recording import read_session
from phonedeblur.source import McapSource

pytest.importorskip("websockets")
from websockets.sync.client import connect  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


class Client:
    """A Foxglove WebSocket client: subscribes to every advertised channel and collects
    ``(topic, log_time_ns, payload)`` from the binary message-data frames (opcode 1:
    subscription id u32, log time u64, payload)."""

    def __init__(self, url: str, timeout_s: float = 30.0):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.ws = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.topics: dict[int, str] = {}
        self.received: list[tuple[str, int, bytes]] = []
        self.server_info = None
        self._subscribed = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        sub_id = 0
        while not self._stop:
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            if isinstance(m, str):
                msg = json.loads(m)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        sub_id += 1
                        self.topics[sub_id] = ch["topic"]
                        subs.append({"id": sub_id, "channelId": ch["id"]})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    self._subscribed.set()
            elif m[0] == 1:
                sid = int.from_bytes(m[1:5], "little")
                t = int.from_bytes(m[5:13], "little")
                self.received.append((self.topics[sid], t, bytes(m[13:])))

    def wait_subscribed(self, timeout=10):
        assert self._subscribed.wait(timeout), "no advertise from the server"
        time.sleep(0.3)  # the subscribe request crosses the socket

    def on(self, topic):
        return [(t, d) for tp, t, d in self.received if tp == topic]

    def close(self):
        self._stop = True
        self.ws.close()
        self._thread.join(5)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("fox") / "sim.mcap"
    assert main(["simulate", "-o", str(path), "--width", "96", "--height", "64", "--frames", "30",
                 "--focal-px", "90", "--seed", "4"]) == 0
    return path


def test_parse_address():
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_address(":0") == ("127.0.0.1", 0)
    assert parse_address("9001") == ("127.0.0.1", 9001)
    assert parse_address("[::1]:8000") == ("::1", 8000)
    assert parse_address("localhost") == ("localhost", 8765)
    for bad in ("x:y", "1.2.3.4:70000", "::1:80", ""):
        with pytest.raises(ValueError):
            parse_address(bad)
    args = build_parser(["live"]).parse_args(["live", "--port", "loop://", "--foxglove"])
    assert args.foxglove == ("127.0.0.1", 8765)  # loopback by default
    with pytest.raises(SystemExit) as e:
        main(["live", "--port", "loop://", "--foxglove", "h:notaport"])
    assert e.value.code == 64


def test_server_streams_a_session_to_a_websocket_client(recording):
    session, _ = read_session(recording)
    with FoxgloveServer("127.0.0.1", 0) as server:
        assert server.url.startswith("ws://127.0.0.1:") and server.port > 0
        client = Client(server.url)
        client.wait_subscribed()
        assert client.server_info["name"] == "phonedeblur"
        assert {"/camera/image", "/imu/gyro", "/imu/gyro_sample", "/tf"} <= set(client.topics.values())
        source = McapSource(recording, speed=None)
        source.subscribe(server)
        run_live(source, hooks=[])
        deadline = time.monotonic() + 20
        while len(client.on("/imu/gyro_sample")) < len(session.gyro) and time.monotonic() < deadline:
            time.sleep(0.05)
        client.close()
    imgs = client.on("/camera/image")
    assert [t for t, _ in imgs] == [f.timestamp_ns for f in session.frames]
    first = CompressedImage.FromString(imgs[0][1])
    assert first.format == "jpeg" and first.data[:3] == b"\xff\xd8\xff"
    samples = client.on("/imu/gyro_sample")
    np.testing.assert_array_equal([t for t, _ in samples], session.gyro.timestamps_ns)
    w = [[v.x, v.y, v.z] for v in (Vector3.FromString(d) for _, d in samples)]
    np.testing.assert_array_equal(w, session.gyro.omega_rad_s)
    tf = [FrameTransform.FromString(d) for _, d in client.on("/tf")]
    assert len(tf) == 1 and (tf[0].parent_frame_id, tf[0].child_frame_id) == ("imu", "camera")
    assert server.errors == 0


def test_port_in_use_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(FoxgloveServerError, match=f"cannot serve Foxglove on 127.0.0.1:{port}"):
            FoxgloveServer("127.0.0.1", port)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _watched_cli(args, port, *, client_timeout_s=30.0):
    """Run ``phonedeblur ARGS --foxglove 127.0.0.1:PORT`` as a subprocess with a :class:`Client`
    connected to its Foxglove server. Yields ``(proc, client)``; when the block ends the command
    is waited for (120 s) and its ``(stdout, stderr)`` put in ``proc.output``; a command still
    running afterwards is killed."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "phonedeblur", *args, "--foxglove", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        client = Client(f"ws://127.0.0.1:{port}", timeout_s=client_timeout_s)
        yield proc, client
        proc.output = proc.communicate(timeout=120)
        time.sleep(0.2)
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_cli_replay_serves_foxglove_while_it_runs(recording):
    port = _free_port()
    with _watched_cli(["replay", str(recording), "--speed", "0.5", "--no-sync", "--quiet"], port) as (proc, client):
        client._subscribed.wait(10)
    _, err = proc.output
    assert proc.returncode == 0, err
    assert f"serving to Foxglove at ws://127.0.0.1:{port}" in err
    assert len(client.on("/camera/image")) >= 5 and len(client.on("/imu/gyro_sample")) >= 50


def test_cli_live_serves_foxglove_from_a_real_device_link(recording):
    """`phonedeblur live --port socket://… --foxglove HOST:PORT`: a simulated device streams
    over a real TCP socket; a WebSocket client watching the Foxglove server receives the
    frames and the per-sample gyro while the session runs."""
    from recorder_protocol.device_sim import DeviceSimulator, TcpServerSink
    from recorder_protocol.phonedeblur_pb2 import Hello

    it = iter(McapSource(recording))
    hello = Hello.FromString(next(it).data)
    msgs = [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]
    sink = TcpServerSink("127.0.0.1", 0, accept_timeout_s=60)
    args = ["live", "--port", f"socket://127.0.0.1:{sink.address[1]}", "--no-sync", "--quiet", "--duration", "60"]
    with _watched_cli(args, _free_port(), client_timeout_s=60) as (proc, client):
        client.wait_subscribed()
        sim = DeviceSimulator(hello, rate=0.7)
        th = threading.Thread(target=lambda: (sim.run(sink, msgs), sink.close()), daemon=True)
        th.start()  # the device streams only once the Foxglove client watches
    th.join(10)
    _, err = proc.output
    assert proc.returncode == 0, err
    session, _ = read_session(recording)
    imgs, samples = client.on("/camera/image"), client.on("/imu/gyro_sample")
    assert [t for t, _ in imgs] == [f.timestamp_ns for f in session.frames]  # every frame, in order
    np.testing.assert_array_equal([t for t, _ in samples], session.gyro.timestamps_ns)
