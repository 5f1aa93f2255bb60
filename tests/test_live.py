"""Live ingest end to end: stream a recording → link (pty, socket://) → live → record.

The recorded MCAP must equal the source message for message (topic, log and publish
time, sequence, bytes); replay and live must give the pipeline the same events; a
``kill -9`` of a recording ``phonedeblur live`` leaves a readable file.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import pytest

from phonedeblur.live import FrameHook, IncrementalRecorder, LiveConfig, LivePipeline, run_live
from phonedeblur.recording import TOPICS, VIEW_TOPICS, iter_raw_messages, read_session, write_session
from phonedeblur.simulate import SimConfig, simulate_session
from phonedeblur.source import LinkSource, McapSource
from recorder_protocol.device_sim import DeviceSimulator, PtySink, TcpServerSink
from recorder_protocol.link import LinkConfig
from recorder_protocol.phonedeblur_pb2 import Hello, Shutter
from recorder_protocol.protocol import TYPE_FOR_TOPIC

FAST = LinkConfig(read_timeout_s=0.01, reconnect_interval_s=0.05, reconnect_timeout_s=1.0, idle_timeout_s=None)
#: How long a device waits for a host that is not reading before dropping a message, where
#: a test needs it never to drop: the device is then paced by the host's reads (TCP flow
#: control, a full pty buffer), whatever the load. It bounds a hang; it is not a sleep.
BACK_PRESSURE_S = 300.0


def raw(path):
    """The recording-format messages of a file (the derived Foxglove views left out: each
    writer derives them itself)."""
    return [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data) for m in iter_raw_messages(path)
            if m.topic not in VIEW_TOPICS]


def device_messages(path):
    """(hello, [(type, time, payload)]) of a recording, as `phonedeblur stream` sends them."""
    it = iter(McapSource(path))
    hello = Hello.FromString(next(it).data)
    hello.session_id = 1234
    return hello, [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]


def stream_in_thread(sink, hello, msgs, rate=None, extra=()):
    sim = DeviceSimulator(hello, rate=rate)
    th = threading.Thread(target=lambda: (sim.run(sink, list(msgs) + list(extra)), sink.close()), daemon=True)
    th.start()
    return sim, th


class CountingHook(FrameHook):
    name = "count"

    def __init__(self):
        self.frames, self.gyro = [], 0

    def on_gyro(self, state, gyro):
        self.gyro += len(gyro)

    def on_frame(self, state, index):
        f = state.frame(index)
        # the hook is called once the gyro covers the frame's exposure
        assert state.gyro_end_ns >= state.frame_end_gyro_ns(index)
        self.frames.append(f.sequence)


def test_topic_map_matches_the_recording_format():
    """Every link message type has a recording topic and every recording topic a link type."""
    assert set(TYPE_FOR_TOPIC) == set(TOPICS), (sorted(set(TYPE_FOR_TOPIC) - set(TOPICS)),
                                                sorted(set(TOPICS) - set(TYPE_FOR_TOPIC)))


def test_pty_end_to_end_recording_equals_source(small_recording, tmp_path):
    hello, msgs = device_messages(small_recording)
    sink = PtySink()
    out = tmp_path / "live.mcap"
    hook = CountingHook()
    sim, th = stream_in_thread(sink, hello, msgs)
    summary = run_live(LinkSource(sink.slave_path, FAST, max_duration_s=30), record=out, hooks=[hook])
    th.join(10)
    assert summary.ended_by == "goodbye"
    assert raw(out) == raw(small_recording)
    session, report = read_session(out)
    src, _ = read_session(small_recording)
    assert not report.truncated and not report.problems
    assert [f.timestamp_ns for f in session.frames] == [f.timestamp_ns for f in src.frames]
    assert session.device.model == src.device.model and session.metadata["simulator_scene"] == "astronaut"
    assert hook.frames == [f.sequence for f in src.frames] and hook.gyro == len(src.gyro)
    assert summary.source_stats["crc_errors"] == 0 and sum(summary.source_stats["lost_frames"].values()) == 0


def test_socket_end_to_end_recording_equals_source(small_recording, tmp_path):
    hello, msgs = device_messages(small_recording)
    sink = TcpServerSink("127.0.0.1", 0)
    out = tmp_path / "live.mcap"
    sim, th = stream_in_thread(sink, hello, msgs)
    summary = run_live(LinkSource(f"socket://127.0.0.1:{sink.address[1]}", FAST, max_duration_s=30),
                       record=out, hooks=[])
    th.join(10)
    assert summary.ended_by == "goodbye"
    assert raw(out) == raw(small_recording)


def test_replay_and_live_feed_the_pipeline_the_same_events(small_recording):
    seen_file = []
    src = McapSource(small_recording)
    src.subscribe(seen_file.append)
    LivePipeline(hooks=[]).run(src)

    hello, msgs = device_messages(small_recording)
    sink = PtySink()
    seen_link = []
    ls = LinkSource(sink.slave_path, FAST, max_duration_s=30)
    ls.subscribe(seen_link.append)
    _, th = stream_in_thread(sink, hello, msgs)
    LivePipeline(hooks=[]).run(ls)
    th.join(10)

    def key(evs):
        return [(e.kind, e.topic, e.log_time_ns, e.data) for e in evs if e.kind == "message"]

    assert key(seen_link) == key(seen_file) and len(key(seen_file)) > 20
    assert [e.kind for e in seen_file][0] == [e.kind for e in seen_link][0] == "hello"


def test_shutter_message_deblurs_the_frame_it_names(small_recording, tmp_path):
    hello, msgs = device_messages(small_recording)
    # the shutter names frame 2 and arrives after frame 3
    t3 = [t for ty, t, _ in msgs if ty == 3][3]
    i = max(k for k, (ty, t, _) in enumerate(msgs) if t <= t3)
    shutter = (8, t3, Shutter(timestamp_ns=t3, frame_sequence=2).SerializeToString())
    msgs = msgs[:i + 1] + [shutter] + msgs[i + 1:]
    sink = PtySink()
    done = []
    calls = []

    def fake_deblur(session, index):
        calls.append(session.frames[index].sequence)
        return "result"

    _, th = stream_in_thread(sink, hello, msgs)
    pipe = LivePipeline(hooks=[], deblur=fake_deblur, on_deblur=lambda r, f: done.append((r, f.sequence)))
    pipe.run(LinkSource(sink.slave_path, FAST, max_duration_s=30))
    th.join(10)
    assert calls == [2] and done == [("result", 2)]


def test_deblur_at_end_runs_the_real_pipeline(small_recording):
    got = []
    pipe = LivePipeline(hooks=[], config=LiveConfig(deblur_at_end=True, allow_unsynced=True),
                        on_deblur=lambda r, f: got.append((r, f)))
    summary = pipe.run(McapSource(small_recording))
    assert len(got) == 1 and got[0][1].sequence == 5
    assert got[0][0].image.shape == got[0][1].image.shape
    assert summary.deblurred[0]["sequence"] == 5


def test_deblur_without_a_good_sync_is_refused_by_default(small_recording):
    got = []
    pipe = LivePipeline(hooks=[], config=LiveConfig(deblur_at_end=True), on_deblur=lambda r, f: got.append(r))
    summary = pipe.run(McapSource(small_recording))  # 6 frames: too few for any sync
    assert not got
    err = summary.deblurred[0]["error"]
    # the hint names live's own option (was: `--sync recording`, which live does not have)
    assert "Refusing" in err and "--allow-unsynced" in err and "--sync recording" not in err


def test_failing_hook_is_switched_off_and_ingest_goes_on(small_recording, tmp_path):
    class Broken(FrameHook):
        name = "broken"

        def on_frame(self, state, index):
            raise RuntimeError("boom")

    rec = IncrementalRecorder(tmp_path / "r.mcap")
    src = McapSource(small_recording)
    src.subscribe(rec)
    summary = LivePipeline(hooks=[Broken()], recorder=rec).run(src)
    rec.close()
    assert summary.frames == 6 and "boom" in summary.hooks["broken_error"]
    assert raw(tmp_path / "r.mcap") == raw(small_recording)


@pytest.fixture(scope="module")
def longer_recording(tmp_path_factory):
    cfg = replace(SimConfig(), width=96, height=64, n_frames=90, focal_px=100.0, exposure_ns=10_000_000,
                  readout_ns=10_000_000)
    session, encoded = simulate_session("checker", cfg, rng=1)
    path = tmp_path_factory.mktemp("long") / "long.mcap"
    write_session(path, session, encoded_frames=encoded)
    return path


def test_kill_9_leaves_a_readable_recording(longer_recording, tmp_path):
    """``phonedeblur live`` in a subprocess records a 3.6 s stream; kill -9 at ~1.5 s of it.
    The file reads as truncated and holds exactly the source's first messages; the loss
    (stream time between the last recorded message and the kill) is printed."""
    hello, msgs = device_messages(longer_recording)
    sink = PtySink()
    out = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "phonedeblur", "live", "--port", sink.slave_path, "--record",
                             str(out), "--no-sync", "--quiet", "--flush-interval", "0.2"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sim = DeviceSimulator(hello, rate=1.0)
    stop = threading.Event()
    th = threading.Thread(target=lambda: sim.run(sink, msgs, stop=stop, wait_host_s=30), daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and sim.report.stream_s == 0 and sim.report.messages_sent < 1:
            time.sleep(0.05)
        time.sleep(1.5)
        sent_at_kill = sim.report.messages_sent
        t_kill_ns = None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        stop.set()
        th.join(10)
        sink.close(linger_s=0)
    session, report = read_session(out)
    got = raw(out)
    src = raw(longer_recording)
    assert report.truncated
    assert got == src[:len(got)] and len(session.frames) >= 10
    # messages sent before the kill (less the hello, heartbeats) that are not in the file
    t_last = got[-1][1]
    t_kill_ns = msgs[min(sent_at_kill, len(msgs)) - 1][1]
    lost_s = (t_kill_ns - t_last) * 1e-9
    print(f"\nkill -9: {len(got)} of ~{sent_at_kill} messages sent before the kill are in the file; "
          f"last recorded message {lost_s * 1e3:.0f} ms of stream before the kill")
    assert lost_s < 2.0


# --------------------------------------------------------------------------- live sync (#23.1)
@pytest.fixture(scope="module")
def stream150(tmp_path_factory):
    """A 150-frame (5 s at 30 fps) simulated session: enough for the live sync to start
    (``SyncConfig.live_init_s`` = 3 s of pairs, plus the ±300 ms td search window)."""
    cfg = replace(SimConfig(), width=160, height=120, n_frames=150, focal_px=160.0, exposure_ns=10_000_000,
                  readout_ns=15_000_000, latent_frames=1)
    session, encoded = simulate_session("astronaut", cfg, rng=3)
    path = tmp_path_factory.mktemp("s150") / "s150.mcap"
    write_session(path, session, encoded_frames=encoded)
    return path, session.truth.calibration


def _good_live_sync(sync_out: dict, truth) -> None:
    assert sync_out["verdict"] == "good", sync_out["reason"]
    assert abs(sync_out["td_ms"] - truth.td_ns / 1e6) < 1.0
    assert abs(sync_out["focal_px"] / truth.focal_px - 1) < 0.02
    assert abs(sync_out["readout_ms"] - truth.readout_ns / 1e6) < 1.5
    # the stated one-sigmas cover the errors (was: td 12.24 ± 0.065 ms against 12.0, 3.7σ);
    # the stream and so the estimate are the same on every run (no drops; see the socket test)
    for key, std, true in (("td_ms", "td_std_ms", truth.td_ns / 1e6), ("focal_px", "focal_std_px", truth.focal_px),
                           ("readout_ms", "readout_std_ms", truth.readout_ns / 1e6)):
        assert abs(sync_out[key] - true) <= 2 * sync_out[std], (key, sync_out[key], sync_out[std], true)


def test_live_sync_initialises_while_streaming_over_a_socket(stream150):
    """Was: 'not initialised: 150 frames, 149 pairs buffered' (the init waited for the gyro
    to pass the newest frame by 300 ms, which a stream never does). Now it starts from the
    covered prefix while frames still come, and the end-of-stream deblur uses its estimate
    with the default ``allow_unsynced=False``.

    Robust to load by design (it failed ~1 run in 3 at load 20 when the consumer fell
    behind and the link dropped frames): the link queue holds the whole stream and the
    device blocks on the host's reads rather than dropping, so every message arrives,
    in the device's order, and what the pipeline does depends on that order only (the
    frame at which the sync starts is counted in frames received, not in wall time)."""
    from phonedeblur.live import SyncHook

    path, truth = stream150
    hello, msgs = device_messages(path)
    sink = TcpServerSink("127.0.0.1", 0, stall_timeout_s=BACK_PRESSURE_S)
    sim, th = stream_in_thread(sink, hello, msgs, rate=3.0)   # paced: 5 s of stream in ~1.7 s
    hook = SyncHook()
    got = []
    link = replace(FAST, max_queued_frames=len(msgs))
    summary = run_live(LinkSource(f"socket://127.0.0.1:{sink.address[1]}", link, max_duration_s=BACK_PRESSURE_S),
                       hooks=[hook], config=LiveConfig(deblur_at_end=True), on_deblur=lambda r, f: got.append((r, f)))
    th.join(60)
    assert summary.ended_by == "goodbye"
    # exact accounting: nothing dropped on either side
    assert sim.report.dropped_messages == 0 and summary.source_stats["queue_dropped_frames"] == 0
    assert summary.source_stats["frames"] == sim.report.frames_sent and summary.frames == 150
    n_init, _ = hook.initialised_at
    assert n_init < summary.frames - 10, f"initialised only at frame {n_init} of {summary.frames}"
    _good_live_sync(summary.hooks["sync"], truth)
    assert summary.deblurred and "error" not in summary.deblurred[0], summary.deblurred
    assert summary.deblurred[0]["calibration"] == "sync estimate"
    assert got and got[0][0].image.shape == got[0][1].image.shape


def test_live_cli_over_a_pty_syncs_and_deblurs_on_shutter_without_allow_unsynced(stream150, tmp_path):
    """``phonedeblur live`` (a subprocess) over a real pty: the device's shutter after frame
    130 names frame 125; the frame is deblurred with the live sync's estimate, no
    ``--allow-unsynced``."""
    import json

    path, truth = stream150
    hello, msgs = device_messages(path)
    frame_t = [t for ty, t, _ in msgs if ty == 3]
    t130 = frame_t[130]
    i = max(k for k, (ty, t, _) in enumerate(msgs) if t <= t130 + 40_000_000)
    msgs = msgs[:i + 1] + [(8, t130, Shutter(timestamp_ns=t130, frame_sequence=125).SerializeToString())] \
        + msgs[i + 1:]
    sink = PtySink(stall_timeout_s=BACK_PRESSURE_S)
    out_dir = tmp_path / "deblurred"
    # the link queue holds the whole stream: no frame is dropped for a slow (loaded) host
    proc = subprocess.Popen([sys.executable, "-m", "phonedeblur", "live", "--port", sink.slave_path, "--json",
                             "--deblur-dir", str(out_dir), "--duration", "300", "--queue-frames", str(len(msgs))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = DeviceSimulator(hello, rate=3.0)
    th = threading.Thread(target=lambda: (sim.run(sink, msgs, wait_host_s=30), sink.close()), daemon=True)
    th.start()
    try:
        out, err = proc.communicate(timeout=BACK_PRESSURE_S)
    finally:
        proc.kill()
        th.join(10)
    assert proc.returncode == 0, err
    s = json.loads(out)
    assert s["ended_by"] == "goodbye" and s["frames"] == 150 and s["source_stats"]["queue_dropped_frames"] == 0
    assert sim.report.dropped_messages == 0
    _good_live_sync(s["hooks"]["sync"], truth)
    assert s["hooks"]["sync_initialised_at_frame"] < 125
    assert [d.get("sequence") for d in s["deblurred"]] == [125], s["deblurred"]
    assert s["deblurred"][0]["calibration"] == "sync estimate"
    assert (out_dir / "deblurred_000125.png").is_file()


# --------------------------------------------------------------------------- reports (#23.6)
class NoHelloDevice(DeviceSimulator):
    """A device whose hello is lost on the link: everything else arrives."""

    def _hello(self, sink, time_ns):
        self._greet = False


def test_recorded_count_includes_messages_held_for_a_lost_hello(small_recording, tmp_path):
    """Was: 'recorded 0 messages' when 13 were recorded (messages held until a hello came
    were written at close, after the count was taken). The count equals the file's."""
    hello, msgs = device_messages(small_recording)
    sink = PtySink(stall_timeout_s=BACK_PRESSURE_S)
    sim = NoHelloDevice(hello, rate=None)
    th = threading.Thread(target=lambda: (sim.run(sink, msgs, wait_host_s=60), sink.close()), daemon=True)
    th.start()
    out = tmp_path / "nohello.mcap"
    summary = run_live(LinkSource(sink.slave_path, FAST, max_duration_s=BACK_PRESSURE_S), record=out, hooks=[])
    th.join(60)
    assert summary.ended_by == "goodbye" and sim.report.hellos == 0
    in_file = [m for m in iter_raw_messages(out) if m.topic not in VIEW_TOPICS]
    assert summary.recorded_messages == len(in_file) == len(msgs) > 0
    assert [m.data for m in in_file] == [p for _, _, p in msgs]


def test_live_exits_2_when_the_device_goes_away_for_good(small_recording, tmp_path):
    """Was: exit 0 after 'went away and did not come back'. The device sends half the
    stream over a real socket and vanishes; `live --no-reconnect --record` keeps what
    came, says so, and exits 2 without a traceback (also with --json)."""
    hello, msgs = device_messages(small_recording)
    half = msgs[:len(msgs) // 2]
    for flags in ([], ["--json"]):
        sink = TcpServerSink("127.0.0.1", 0, stall_timeout_s=BACK_PRESSURE_S)
        out = tmp_path / f"gone{len(flags)}.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "phonedeblur", "live", "--port",
                                 f"socket://127.0.0.1:{sink.address[1]}", "--no-reconnect", "--no-sync", "--quiet",
                                 "--record", str(out)] + flags,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def vanish():
            sim = DeviceSimulator(hello, rate=None)
            # send half the stream, never the goodbye: then the connection closes
            sim._send = _no_goodbye(sim._send)
            sim.run(sink, half, wait_host_s=60)
            sink.disconnect()
            sink.server.close()

        th = threading.Thread(target=vanish, daemon=True)
        th.start()
        try:
            stdout, stderr = proc.communicate(timeout=BACK_PRESSURE_S)
        finally:
            proc.kill()
            th.join(60)
        assert proc.returncode == 2, (stdout, stderr)
        assert "Traceback" not in stderr
        assert "went away and did not come back" in (stdout + stderr)
        n_file = sum(1 for m in iter_raw_messages(out) if m.topic not in VIEW_TOPICS)
        assert n_file == len(half)
        assert f"recorded {n_file} messages" in (stdout + stderr)


def _no_goodbye(send):
    """Wrap ``DeviceSimulator._send`` so that the goodbye frame is never sent."""
    from recorder_protocol.framing import MsgType

    def wrapped(sink, frames, *, offline=False):
        if frames and frames[0][5] == MsgType.GOODBYE:
            return False
        return send(sink, frames, offline=offline)

    return wrapped


# --------------------------------------------------------------------------- deblur window (#23 rem. 4)
@pytest.mark.parametrize("min_pairs, frames", [(10, 17), (20, 21)])
def test_live_deblur_window_holds_the_pairs_the_sync_needs(min_pairs, frames, tmp_path):
    """Was: the deblur of the newest frame got a window of 9 frames (8 before it), i.e. 8
    pairs against the offline sync's ``min_pairs`` 10, so short bursts could never sync
    live. The window is shifted at the stream's end and never smaller than
    ``min_pairs + 1`` frames: one place (``LivePipeline.window_frames``) decides from
    ``LiveConfig.deblur_window`` and the sync's ``min_pairs``."""
    from phonedeblur.sync.config import SyncConfig

    cfg = replace(SimConfig(), width=64, height=48, n_frames=24, focal_px=60.0)
    session, encoded = simulate_session("checker", cfg, rng=2)
    path = tmp_path / "burst.mcap"
    write_session(path, session, encoded_frames=encoded)
    got = []
    live = LiveConfig(deblur_at_end=True, sync_config=SyncConfig(min_pairs=min_pairs))
    pipe = LivePipeline(hooks=[], config=live, deblur=lambda s, i: got.append((len(s.frames), s.frames[i].sequence)))
    pipe.run(McapSource(path))
    assert pipe.window_frames() == frames
    assert got == [(frames, session.frames[-1].sequence)]    # the newest frame, with a full window
    assert got[0][0] - 1 >= min_pairs
    # a frame in the middle is centred; one at the start gets the window after it
    st = pipe.state
    s, pos = st.session(12, frames=frames)
    assert len(s.frames) == frames and pos == (frames - 1) // 2
    s, pos = st.session(0, frames=frames)
    assert len(s.frames) == frames and pos == 0
