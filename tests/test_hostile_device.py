"""A hostile device over a real socket and a real pty (#23.2, #23.3).

Every message below has valid CRCs: the framing lets it through, and the message layer,
the one ingest and the recorder must each turn it into a counted drop or a clear problem,
never a traceback, never a stopped session, and never memory beyond a stated bound. The
device is :class:`recorder_protocol.device_sim.DeviceSimulator` playing the small
simulated session with hostile messages spliced in; the host is :func:`run_live` with a
recorder, as ``phonedeblur live --record`` runs it.
"""

from __future__ import annotations

import json
import threading
import tracemalloc
from dataclasses import replace

import numpy as np
import pytest

from phonedeblur.live import run_live
from phonedeblur.recording import read_session
from phonedeblur.source import LinkSource, McapSource
from recorder_protocol import CompressedImage, FrameInfo, GyroBatch
from recorder_protocol.device_sim import DeviceSimulator, PtySink, TcpServerSink
from recorder_protocol.framing import MsgType
from recorder_protocol.link import LinkConfig
from recorder_protocol.phonedeblur_pb2 import Chunk, Heartbeat, Hello
from recorder_protocol.protocol import MAX_MESSAGE_BYTES, MessageDecoder

FAST = LinkConfig(read_timeout_s=0.01, reconnect_interval_s=0.05, reconnect_timeout_s=1.0, idle_timeout_s=None)
#: The device waits this long for a host that is not reading before it drops a message.
#: Here the device must never drop (the tests count drops exactly), so it is long: the
#: device is paced by what the host reads (TCP flow control, a full pty buffer) however
#: loaded the machine is. It bounds a hang, it is not a sleep.
BACK_PRESSURE_S = 300.0


def device_messages(path):
    it = iter(McapSource(path))
    hello = Hello.FromString(next(it).data)
    hello.session_id = 99
    return hello, [(ev.msg_type, ev.log_time_ns, ev.data) for ev in it]


def play(kind, hello, msgs, tmp_path, record=True):
    """Run the device on a real socket or pty and the host on it; returns (summary, peak
    Python allocation of the host while it ran, the recording path).

    Robust to load by design: the device blocks on the host's reads instead of dropping
    (``BACK_PRESSURE_S``) and sends as fast as the host takes it, the link queue holds
    the whole stream (no frame can be dropped for a slow consumer), and what the device
    put on the wire is checked exactly against what the host counted; the outcome then
    depends on the message order only, never on timing."""
    sink = (TcpServerSink("127.0.0.1", 0, stall_timeout_s=BACK_PRESSURE_S) if kind == "socket"
            else PtySink(stall_timeout_s=BACK_PRESSURE_S))
    url = f"socket://127.0.0.1:{sink.address[1]}" if kind == "socket" else sink.slave_path
    sim = DeviceSimulator(hello, rate=None)
    th = threading.Thread(target=lambda: (sim.run(sink, msgs, wait_host_s=60), sink.close(linger_s=30)), daemon=True)
    out = tmp_path / f"{kind}.mcap"
    cfg = replace(FAST, max_queued_frames=len(msgs) + 10)
    tracemalloc.start()
    try:
        th.start()
        summary = run_live(LinkSource(url, cfg, max_duration_s=BACK_PRESSURE_S), record=out if record else None,
                           hooks=[])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        th.join(60)
    rep = sim.report
    # exact accounting: the device dropped nothing, the whole stream and its goodbye arrived
    assert rep.dropped_messages == 0 and rep.offline_messages == 0, rep
    assert summary.ended_by == "goodbye", summary.ended_by
    assert summary.source_stats["queue_dropped_frames"] == 0
    assert summary.source_stats["frames"] == rep.frames_sent, (summary.source_stats["frames"], rep.frames_sent)
    return summary, peak, out


def first_time(msgs, mtype):
    return next(i for i, (t, _, _) in enumerate(msgs) if t == mtype)


KINDS = ["socket", "pty"]


@pytest.mark.parametrize("kind", KINDS)
def test_malformed_shutter_is_counted_not_fatal(small_recording, tmp_path, kind):
    """Was: DecodeError escaped `live` (exit 1)."""
    hello, msgs = device_messages(small_recording)
    i = first_time(msgs, MsgType.IMAGE)
    msgs.insert(i + 1, (MsgType.SHUTTER, msgs[i][1], b"\xff\xff\xff"))
    s, peak, _ = play(kind, hello, msgs, tmp_path, record=False)
    assert s.ended_by == "goodbye" and s.frames == 6
    assert s.source_stats["malformed"] == 1 and not s.deblurred


@pytest.mark.parametrize("kind", KINDS)
def test_one_out_of_order_gyro_timestamp_costs_one_sample(small_recording, small_session, tmp_path, kind):
    """Was: one bad timestamp in a batch aborted the session (the filter compared against
    unfiltered neighbours and built a non-monotonic GyroSeries)."""
    hello, msgs = device_messages(small_recording)
    k = [i for i, m in enumerate(msgs) if m[0] == MsgType.GYRO][3]
    b = GyroBatch.FromString(msgs[k][2])
    b.timestamp_ns[5] = b.timestamp_ns[5] + 10**9   # a spike one second ahead
    msgs[k] = (MsgType.GYRO, msgs[k][1], b.SerializeToString())
    s, _, out = play(kind, hello, msgs, tmp_path)
    assert s.ended_by == "goodbye" and s.frames == 6
    assert s.gyro_samples == len(small_session.gyro) - 1
    assert s.problems == {"/imu/gyro: samples out of order or repeated": 1}
    # the recording holds the batch as sent; the file reader applies the same rule
    session, report = read_session(out)
    assert len(session.gyro) == len(small_session.gyro) - 1
    assert report.problem_counts == {"/imu/gyro: samples out of order or repeated": 1}


@pytest.mark.parametrize("kind", KINDS)
def test_negative_time_is_recorded_and_the_file_finished(small_recording, tmp_path, kind):
    """Was: `struct.error` in --record and a file without footer. The message keeps its
    own timestamps; its MCAP log time (unsigned) is written as 0 and counted."""
    hello, msgs = device_messages(small_recording)
    t, ty, payload = msgs[0][1], msgs[0][0], msgs[0][2]
    msgs[0] = (ty, -5, payload)
    s, _, out = play(kind, hello, msgs, tmp_path)
    assert s.ended_by == "goodbye" and s.recorded_messages == len(msgs)
    assert any("negative" in p for p in s.problems)
    session, report = read_session(out)
    assert not report.truncated and len(session.frames) == 6


@pytest.mark.parametrize("kind", KINDS)
def test_hello_with_a_rounded_rotation_is_re_orthonormalised(small_recording, tmp_path, kind):
    """Was: a hello with R rounded to 4 decimals (0.7071) killed the session, leaving an
    empty recording (tolerance 1e-6)."""
    hello, msgs = device_messages(small_recording)
    c = np.sqrt(0.5)
    R = np.array([[c, -c, 0], [c, c, 0], [0, 0, 1.0]]).round(4)
    del hello.device.r_cam_imu[:]
    hello.device.r_cam_imu.extend(R.ravel().tolist())
    s, _, out = play(kind, hello, msgs, tmp_path)
    assert s.ended_by == "goodbye" and s.frames == 6
    assert s.problems == {"R_cam_imu re-orthonormalised": 1}
    session, _ = read_session(out)
    Rr = session.device.R_cam_imu
    assert np.allclose(Rr @ Rr.T, np.eye(3), atol=1e-9) and np.abs(Rr - R).max() < 1e-4


@pytest.mark.parametrize("kind", KINDS)
def test_heartbeat_flood_with_forged_counters_stays_bounded(small_recording, tmp_path, kind):
    """Was: heartbeat/goodbye sequence keys grew without bound (300 heartbeats: 135 ->
    870 MB) and the loss count read 'lost 9000000'. Only protocol types are taken."""
    hello, msgs = device_messages(small_recording)
    i = first_time(msgs, MsgType.IMAGE)
    msgs[i:i] = [(MsgType.HEARTBEAT, msgs[i][1],
                  Heartbeat(next_sequence={1000 + 3000 * j + k: 30_000 for k in range(3000)}).SerializeToString())
                 for j in range(300)]   # 900 000 distinct forged counters
    s, peak, _ = play(kind, hello, msgs, tmp_path, record=False)
    print(f"\nheartbeat flood ({kind}): peak Python allocation {peak / 1e6:.1f} MB")
    assert s.ended_by == "goodbye" and s.frames == 6
    assert sum(s.source_stats["lost_frames"].values()) == 0
    assert peak < 40e6


def test_partial_chunks_of_every_type_stay_within_the_stated_bound():
    """Was: partial chunked messages were kept for all 255 types (253 MiB buffered against
    a documented 14 MiB; up to 4 GiB at the default limit). Now chunks of a non-protocol
    type are malformed and all partials together stay within MAX_MESSAGE_BYTES (16 MiB)."""
    from recorder_protocol.framing import encode_frame

    dec = MessageDecoder()
    piece = b"\0" * 60000
    peak = 0
    seq = 0
    for rnd in range(20):
        for t in range(256):
            c = Chunk(message_type=t, message_id=0, total_size=MAX_MESSAGE_BYTES, offset=rnd * len(piece), data=piece)
            dec.feed(encode_frame(MsgType.CHUNK, c.SerializeToString(), sequence=seq))
            seq += 1
            peak = max(peak, dec.buffered)
    print(f"\npartial chunks of 256 types x 20 pieces: peak buffered {peak / 2**20:.1f} MiB, "
          f"bound {dec.bound / 2**20:.1f} MiB")
    assert peak <= dec.bound < 17 * 2**20
    assert dec.stats.malformed >= 20 * (256 - 13)


@pytest.mark.parametrize("kind", KINDS)
def test_image_bomb_over_the_link_is_refused_from_its_header(small_recording, tmp_path, kind):
    """Was: images were decoded before their size was checked (a 389 KB 20000x20000 PNG
    took live to 2.97 GB). Now the header is checked on arrival, the same rule as files."""
    from test_recording import _png_bomb

    hello, msgs = device_messages(small_recording)
    bomb = _png_bomb(8000, 8000)
    t = msgs[-1][1] + 33_000_000
    img = CompressedImage(frame_id="camera", data=bomb, format="png")
    img.timestamp.FromNanoseconds(t)
    msgs += [(MsgType.FRAME_INFO, t, FrameInfo(sequence=77, timestamp_ns=t, width=8000, height=8000)
              .SerializeToString()), (MsgType.IMAGE, t, img.SerializeToString())]
    s, peak, out = play(kind, hello, msgs, tmp_path)
    print(f"\nPNG bomb over {kind}: peak Python allocation {peak / 1e6:.1f} MB")
    assert s.ended_by == "goodbye" and s.frames == 6
    assert s.problems == {"image refused from its header": 1}
    assert peak < 60e6
    _, report = read_session(out)   # the recording keeps what was sent; the file reader refuses it alike
    assert report.problem_counts == {"image refused from its header": 1}


@pytest.mark.parametrize("kind", KINDS)
def test_reserved_types_are_counted_and_shown(small_recording, tmp_path, kind):
    """Was: `unknown_types` counted but not in the link statistics."""
    hello, msgs = device_messages(small_recording)
    msgs[3:3] = [(200, msgs[3][1], b"x" * 100)] * 5
    s, _, _ = play(kind, hello, msgs, tmp_path, record=False)
    assert s.ended_by == "goodbye" and s.frames == 6
    assert s.source_stats["unknown_types"] == 5
    json.dumps(s.source_stats)


def test_a_gyro_rate_beyond_any_gyro_range_costs_one_sample(small_recording, small_session, tmp_path):
    """Found by ``fuzz_framing.py --pipeline``: a finite but absurd rate (1e300 rad/s)
    was kept and overflowed the integration (NaN orientations). Samples beyond
    ``IngestLimits.max_gyro_rate_rad_s`` are dropped and counted, on the link and in the file."""
    import warnings

    hello, msgs = device_messages(small_recording)
    k = [i for i, m in enumerate(msgs) if m[0] == MsgType.GYRO][2]
    b = GyroBatch.FromString(msgs[k][2])
    b.omega_y_rad_s[4] = 1e300
    msgs[k] = (MsgType.GYRO, msgs[k][1], b.SerializeToString())
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        s, _, out = play("socket", hello, msgs, tmp_path)
        session, report = read_session(out)
    assert s.gyro_samples == len(small_session.gyro) - 1
    assert s.problems == {"/imu/gyro: samples beyond the gyro range": 1}
    assert report.problem_counts == {"/imu/gyro: samples beyond the gyro range": 1}
    assert len(session.gyro) == len(small_session.gyro) - 1 and np.all(np.abs(session.gyro.omega_rad_s) < 1e3)
