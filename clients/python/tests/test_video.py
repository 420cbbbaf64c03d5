"""Evaluation-episode videos (uspc_client.video, `uspc-worker --record-video`): the headless GL
choice and its failure message, the PutEpisodeMedia chunking, the MP4 (H.264) encoder, the
recorder (on video_envs' tiny rendering environment: its episodes, its upload and resend after
a lost answer, its stop), the browser test's fixture, and the worker recording real
SafetyPointCircle1-v0 episodes against the fake server. The same against the real server is
in test_integration.py (test_worker_records_evaluation_videos)."""

from __future__ import annotations

import argparse
import importlib.util
import io
import os
import threading

import grpc
import numpy as np
import pytest

from fake_server import FakeServer
from helpers import finish, start_worker
from uspc_client import UspcClient, env_spec_from_spaces, pb
from uspc_client import video

HAS_AV = importlib.util.find_spec("av") is not None
HAS_SG = importlib.util.find_spec("safety_gymnasium") is not None
HAS_MUJOCO = importlib.util.find_spec("mujoco") is not None
needs_av = pytest.mark.skipif(not HAS_AV, reason="PyAV is not installed (pip install './clients/python[video]')")


# ----- headless GL ---------------------------------------------------------------------------


def test_gl_failure_message_names_both_backends_and_what_to_install():
    tried = []

    def probe(backend):
        tried.append(backend)
        return False, f"{backend} said no"

    environ: dict = {}
    with pytest.raises(video.GLUnavailable) as exc:
        video.choose_gl_backend(probe=probe, environ=environ)
    msg = str(exc.value)
    assert tried == ["egl", "osmesa"]
    assert "MUJOCO_GL=egl: egl said no" in msg and "MUJOCO_GL=osmesa: osmesa said no" in msg, msg
    for need in ("libegl1", "libegl-mesa0", "libosmesa6", "PyOpenGL", "--record-video"):
        assert need in msg, (need, msg)
    assert environ == {}, "nothing is set when no back end works"


def test_gl_choice_tries_egl_then_osmesa_and_sets_the_environment():
    environ: dict = {}
    got = video.choose_gl_backend(probe=lambda b: (b == "osmesa", "no"), environ=environ)
    assert got == "osmesa"
    assert environ == {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    environ = {}
    assert video.choose_gl_backend(probe=lambda b: (True, ""), environ=environ) == "egl"
    assert environ["MUJOCO_GL"] == "egl"


def test_a_preset_mujoco_gl_is_the_only_one_tried():
    tried = []

    def probe(backend):
        tried.append(backend)
        return False, "nope"

    with pytest.raises(video.GLUnavailable, match="MUJOCO_GL=glfw: nope"):
        video.choose_gl_backend(probe=probe, environ={"MUJOCO_GL": "glfw"})
    assert tried == ["glfw"]


@pytest.mark.skipif(not HAS_MUJOCO, reason="mujoco is not installed (the Python 3.10 stack has it)")
def test_the_real_probe_reports_a_bad_backend_by_its_error():
    ok, why = video.probe_gl("no-such-backend", timeout=60)
    assert not ok and "MUJOCO_GL" in why, why


@pytest.mark.skipif(not (HAS_MUJOCO and HAS_AV), reason="needs mujoco and PyAV (the Python 3.10 stack)")
def test_worker_without_gl_exits_one_saying_what_to_install():
    # A MUJOCO_GL that cannot work: the worker probes only it, and stops before connecting.
    rc, out = finish(start_worker("--server", "127.0.0.1:1", "--run", "r", "--env", "SafetyPointCircle1-v0",
                                  "--record-video", "1", env={"MUJOCO_GL": "no-such-backend"}), 120)
    assert rc == 1, out
    assert "MUJOCO_GL=no-such-backend" in out and "libosmesa6" in out and "libegl1" in out, out


# ----- chunking ------------------------------------------------------------------------------


def _header(**kw) -> pb.MediaHeader:
    return pb.MediaHeader(run="r", worker_id="w", round_env_step=100, episode=0, **kw)


def test_media_chunks_header_first_then_at_most_1_mib_each_adding_up_exactly():
    data = os.urandom(5) * ((5 << 20) // 10 + 7)  # 2.5 MiB + 35 bytes
    msgs = list(video.media_chunks(_header(), data))
    assert msgs[0].WhichOneof("part") == "header"
    h = msgs[0].header
    assert h.size == len(data) and h.content_type == "video/mp4" and h.round_env_step == 100
    sizes = [len(m.data) for m in msgs[1:]]
    assert all(m.WhichOneof("part") == "data" for m in msgs[1:])
    assert sizes == [1 << 20, 1 << 20, len(data) - (2 << 20)]
    assert b"".join(m.data for m in msgs[1:]) == data
    # Smaller chunks; an exact multiple has no empty last chunk.
    assert [len(m.data) for m in list(video.media_chunks(_header(), b"x" * 2500, chunk_bytes=1000))[1:]] == [1000, 1000, 500]
    assert [len(m.data) for m in list(video.media_chunks(_header(), b"x" * 2000, chunk_bytes=1000))[1:]] == [1000, 1000]
    # One byte is one chunk.
    assert [len(m.data) for m in list(video.media_chunks(_header(), b"x"))[1:]] == [1]


def test_media_chunks_refuse_what_the_server_would():
    with pytest.raises(ValueError, match="1 to"):
        list(video.media_chunks(_header(), b""))
    with pytest.raises(ValueError, match="1 to"):
        list(video.media_chunks(_header(), b"\0" * ((64 << 20) + 1)))
    with pytest.raises(ValueError, match="chunk_bytes"):
        list(video.media_chunks(_header(), b"x", chunk_bytes=(1 << 20) + 1))


def test_put_episode_media_streams_the_chunks_with_the_token():
    data = bytes(range(256)) * 9000  # 2.2 MiB
    with FakeServer(token="t0k") as s:
        c = UspcClient(s.address, token="t0k")
        c.create_run("r", "uspc-td3lag", env_spec_from_spaces(_Box(3), _Box(2), num_costs=1, cost_limits=[25.0],
                                                             episode_len=10))
        info = c.put_episode_media(pb.MediaHeader(run="r", worker_id="w", round_env_step=7, episode=1,
                                                  model_version=3, reward=1.5, cost=2.0, steps=9), data)
        assert info.bytes == len(data) and not info.duplicate
        again = c.put_episode_media(pb.MediaHeader(run="r", worker_id="w", round_env_step=7, episode=1), data)
        assert again.duplicate and again.id == info.id
        header, got, chunks = s.servicer.media[("r", "w", 7, 1)]
        assert got == data and chunks == [1 << 20, 1 << 20, len(data) - (2 << 20)]
        assert (header.size, header.model_version, header.reward, header.cost, header.steps) == (len(data), 3, 1.5, 2.0, 9)
        bad = UspcClient(s.address, token="wrong")
        with pytest.raises(grpc.RpcError) as exc:
            bad.put_episode_media(pb.MediaHeader(run="r", worker_id="w"), data)
        assert exc.value.code() == grpc.StatusCode.UNAUTHENTICATED
        bad.close()
        c.close()


def _Box(n):
    import gymnasium

    return gymnasium.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)


# ----- encoding ------------------------------------------------------------------------------


@needs_av
def test_encoder_is_h264_yuv420p_and_decodes_to_the_frames():
    import av

    assert video.h264_encoder() == "libx264"
    # Odd sizes lose a column and a row (4:2:0 needs even ones).
    frames = [np.full((33, 47, 3), 10 + 20 * i, np.uint8) for i in range(12)]
    data = video.encode_mp4(frames, fps=30)
    assert data[4:8] == b"ftyp"
    with av.open(io.BytesIO(data)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert (s.codec_context.width, s.codec_context.height) == (46, 32)
    out = video.decode_mp4(data)
    assert len(out) == 12 and out[0].shape == (32, 46, 3)
    # Flat grey frames survive lossy coding within a few levels.
    assert all(abs(int(f[16, 20, 0]) - (10 + 20 * i)) <= 4 for i, f in enumerate(out))
    # +faststart: the index (moov) comes before the data (mdat), so a browser can start playing.
    assert data.index(b"moov") < data.index(b"mdat")


@needs_av
def test_encoder_refuses_frames_of_another_size():
    w = video.Mp4Writer()
    w.add(np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="not the first"):
        w.add(np.zeros((18, 16, 3), np.uint8))
    w.discard()
    with pytest.raises(ValueError, match="no frames"):
        video.Mp4Writer().finish()


@needs_av
def test_the_browser_test_fixture_is_a_short_real_h264_video():
    """tests/fixtures/episode.mp4 (`python -m uspc_client.video --fixture PATH`)."""
    import av
    from pathlib import Path

    path = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "episode.mp4"
    data = path.read_bytes()
    assert 0 < len(data) < 100_000
    with av.open(io.BytesIO(data)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        seconds = float(s.duration * s.time_base) if s.duration else float(c.duration) / 1e6
    assert 1.0 <= seconds <= 2.0, seconds
    frames = video.decode_mp4(data)
    assert len(frames) == 45 and frames[0].shape == (256, 256, 3) and frames[0].std() > 1


# ----- the recorder --------------------------------------------------------------------------


def _args(server: str, **kw) -> argparse.Namespace:
    base = dict(server=server, token=None, tls_ca=None, run="r", env="video_envs:Painted-v0", num_costs=1,
                cost_key="cost", record_video=1, record_video_steps=5, video_size=None, video_camera=None,
                backoff_initial=0.01, backoff_max=0.05, reconnect_timeout=30.0)
    base.update(kw)
    return argparse.Namespace(**base)


def test_recorder_resends_after_a_lost_answer_and_counts_the_duplicate():
    with FakeServer() as s:
        c = UspcClient(s.address)
        c.create_run("r", "uspc-td3lag", env_spec_from_spaces(_Box(3), _Box(2), num_costs=1, cost_limits=[25.0],
                                                             episode_len=10))
        c.close()
        # Stored, but the answer is lost (UNAVAILABLE); the resend is the duplicate.
        s.servicer.media_fail = [grpc.StatusCode.UNAVAILABLE]
        rec = video.VideoRecorder(_args(s.address), "w1")
        try:
            rec._upload(video.Recording(round_env_step=50, episode=0, seed=1, model_version=2, reward=1.0,
                                        cost=0.5, steps=3, data=b"\0\0\0\x18ftypisom" + b"x" * 3000))
        finally:
            rec.close(timeout=10)
        assert s.servicer.media_calls == [("r", "w1", 50, 0)] * 2
        assert (rec.uploaded, rec.duplicates, rec.dropped) == (1, 1, 0)
        # A refusal is not retried: dropped, and said so.
        rec = video.VideoRecorder(_args(s.address), "w1")
        try:
            rec._upload(video.Recording(round_env_step=60, episode=0, seed=1, data=b"y" * 10))
            s.servicer.media_fail = [grpc.StatusCode.INVALID_ARGUMENT]
            rec._upload(video.Recording(round_env_step=70, episode=0, seed=1, data=b"z" * 10))
        finally:
            rec.close(timeout=10)
        assert (rec.uploaded, rec.dropped) == (1, 1)
        assert s.servicer.media_calls[2:] == [("r", "w1", 60, 0), ("r", "w1", 70, 0)]


def _painted_run(s: FakeServer) -> None:
    c = UspcClient(s.address)
    c.create_run("r", "uspc-td3lag", env_spec_from_spaces(_Box(3), _Box(2), num_costs=1, cost_limits=[25.0],
                                                         episode_len=1000))
    c.close()


@needs_av
def test_recorder_plays_deterministic_episodes_and_uploads_what_they_were():
    with FakeServer() as s:
        _painted_run(s)
        rec = video.VideoRecorder(_args(s.address, record_video_steps=7), "w2")
        try:
            rec.submit(120, [11, 12])
        finally:
            rec.close(timeout=60)
        assert (rec.uploaded, rec.dropped) == (2, 0)
        assert sorted(s.servicer.media) == [("r", "w2", 120, 0), ("r", "w2", 120, 1)]
        # Act with explore=false only, one call per step.
        assert s.servicer.explore_flags == [False] * 14
        for (_r, _w, _round, _ep), (h, data, _chunks) in s.servicer.media.items():
            assert (h.steps, h.reward, h.cost, h.content_type) == (7, 7.0, 3.5, "video/mp4")
            frames = video.decode_mp4(data)
            assert len(frames) == 8 and frames[0].shape == (24, 32, 3)
            # Frame k shows step k (grey 10 k), in order.
            assert [round(float(f.mean()) / 10) for f in frames] == list(range(8))


@needs_av
def test_a_stopping_worker_drops_the_recording_under_way_and_says_so():
    with FakeServer() as s:
        _painted_run(s)
        rec = video.VideoRecorder(_args(s.address, record_video_steps=0), "w3")
        rec.submit(10, [1])
        rec.submit(20, [2])
        # The first 1000-step episode is under way: stop now.
        s.servicer.wait_until(lambda: s.servicer.act_calls >= 3, 60, "the recording to start")
        rec.close(timeout=60, abort=True)
        assert rec.uploaded == 0 and rec.dropped == 2
        assert s.servicer.media == {}


@pytest.mark.skipif(not (HAS_SG and HAS_AV), reason="needs safety-gymnasium and PyAV (the Python 3.10 stack)")
def test_worker_records_real_safety_gymnasium_videos_against_the_fake_server():
    """Two evaluation rounds (--eval-every 20, --steps 40), one 5-step video each at 64 x 64:
    both reach the server, decode to 6 frames (reset + 5 steps) and say what they show; the
    training numbers are those of a worker without videos (exactly --steps, one eval per round)."""
    with FakeServer() as s:
        rc, out = finish(start_worker(
            "--server", s.address, "--run", "vid", "--env", "SafetyPointCircle1-v0", "--num-envs", "1",
            "--threads", "--steps", "40", "--eval-every", "20", "--eval-episodes", "1", "--seed", "3",
            "--record-video", "1", "--record-video-steps", "5", "--video-size", "64x64", "--log-every", "60",
        ), 240)
        assert rc == 0, out
        assert "recording 1 video(s) per evaluation round (MUJOCO_GL=" in out, out
        assert "all 40 training transitions acknowledged" in out, out
        keys = sorted(s.servicer.media)
        assert len(keys) == 2, (keys, out)
        rounds = sorted(k[2] for k in keys)
        assert rounds == [20, 40], rounds
        for key in keys:
            header, data, chunks = s.servicer.media[key]
            assert header.content_type == "video/mp4" and header.size == len(data) and header.steps == 5
            assert header.episode == 0 and header.worker_id == key[1]
            frames = video.decode_mp4(data)
            assert len(frames) == 6 and frames[0].shape == (64, 64, 3), (len(frames), frames[0].shape)
            assert frames[0].std() > 1, "a blank frame"
        # The videos are no transitions: the run saw 40 training steps and its usual eval episodes.
        train = sum(len(b.episode_id) - sum(b.eval) for b in s.servicer.batches)
        assert train == 40
        assert "OpenGL_accelerate" not in out, "PyOpenGL's INFO lines are kept out of the worker's log"
        assert "video: 2 uploaded (0 already stored), 0 dropped" in out, out
