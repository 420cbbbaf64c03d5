"""Evaluation-episode videos (`uspc-worker --record-video N`): headless MuJoCo rendering, MP4
(H.264) encoding, the `PutEpisodeMedia` upload, and the recorder thread the worker runs.

* `choose_gl_backend()` picks MuJoCo's headless OpenGL back end before anything imports
  mujoco: `MUJOCO_GL=egl`, else `osmesa`, each tried in a short subprocess that renders one
  tiny frame (a back end that fails can crash or poison the process that tries it). A
  `MUJOCO_GL` already set is the only one tried. Neither working raises `GLUnavailable`, which
  says what to install.
* `Mp4Writer` encodes RGB frames to an in-memory MP4 with PyAV (`av`, the `video` extra): the
  H.264 encoder of the FFmpeg its wheels bundle (libx264), yuv420p, even dimensions,
  `+faststart` so a browser can play it while it loads.
* `media_chunks()` (uspc_client.media) splits an upload into the header message and data
  messages of at most 1 MiB; `UspcClient.put_episode_media` sends them.
* `VideoRecorder` is the worker's background thread: per evaluation round it plays N
  deterministic episodes (Act with explore=false) on its own `render_mode="rgb_array"`
  environment, encodes and uploads each. It has its own client (the worker's server, token,
  TLS CA and worker id) and sends no transitions, so the run's training and evaluation numbers
  are the same with and without it. A lost connection is retried (a re-sent upload is a
  duplicate on the server) until --reconnect-timeout; a video given up on is logged as dropped.

`python -m uspc_client.video --fixture PATH` writes a short real SafetyPointCircle1-v0 video
(tests/fixtures/episode.mp4 of the Rust browser test is made so).
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb
from .media import CHUNK_BYTES, CONTENT_TYPE, MAX_MEDIA_BYTES, media_chunks  # noqa: F401 - re-exported

log = logging.getLogger("uspc-worker")

GL_BACKENDS = ("egl", "osmesa")

# What each back end needs on Debian / Ubuntu (scripts/ci/gl.sh installs both).
_GL_NEEDS = {
    "egl": "apt-get install libegl1 libegl-mesa0 (or a GPU driver's EGL)",
    "osmesa": "apt-get install libosmesa6 and pip install PyOpenGL",
}

# Renders one 16 x 16 frame of a one-geom model with the MUJOCO_GL the environment names.
_PROBE = """
import os, sys
try:
    import mujoco
    import numpy as np
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
    d = mujoco.MjData(m)
    ctx = mujoco.GLContext(16, 16)
    ctx.make_current()
    con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
    scn = mujoco.MjvScene(m, maxgeom=10)
    mujoco.mjv_updateScene(m, d, mujoco.MjvOption(), None, mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, scn)
    rect = mujoco.MjrRect(0, 0, 16, 16)
    mujoco.mjr_render(rect, scn, con)
    rgb = np.zeros((16, 16, 3), dtype=np.uint8)
    mujoco.mjr_readPixels(rgb, None, rect, con)
    print("ok")
    code = 0
except BaseException as e:
    print("error: %s: %s" % (type(e).__name__, e))
    code = 1
sys.stdout.flush()
os._exit(code)  # skips mujoco's GL context finalizers, which can fail noisily at exit
"""


class GLUnavailable(RuntimeError):
    """No headless OpenGL back end renders: the message names each one tried, why it failed,
    and what to install."""


class VideoUnavailable(RuntimeError):
    """--record-video cannot work here (no encoder, no renderer)."""


class _Aborted(Exception):
    """A recording stopped before its episode ended (the worker is stopping)."""


def gl_failure_message(failures: Sequence[tuple[str, str]]) -> str:
    lines = ["--record-video needs headless OpenGL for MuJoCo, and no back end works:"]
    for backend, why in failures:
        lines.append(f"  MUJOCO_GL={backend}: {why.strip() or 'failed'} (needs: {_GL_NEEDS.get(backend, 'its GL library')})")
    lines.append(
        "Install one: EGL (apt-get install libegl1 libegl-mesa0, or a GPU driver) or OSMesa "
        "(apt-get install libosmesa6; pip install PyOpenGL); scripts/ci/gl.sh installs both."
    )
    return "\n".join(lines)


def probe_gl(backend: str, timeout: float = 120.0) -> tuple[bool, str]:
    """Renders one tiny MuJoCo frame in a subprocess with MUJOCO_GL=backend: (worked, why not)."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"the probe did not finish in {timeout:g} s"
    if res.returncode == 0 and "ok" in res.stdout.split():
        return True, ""
    said = [line[len("error: "):] for line in res.stdout.splitlines() if line.startswith("error: ")]
    if said:
        return False, said[-1]
    err = [line for line in (res.stderr or "").strip().splitlines() if line.strip()]
    return False, err[-1] if err else f"the probe exited with {res.returncode}"


def mujoco_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("mujoco") is not None


def choose_gl_backend(
    backends: Sequence[str] | None = None,
    probe: Callable[[str], tuple[bool, str]] = probe_gl,
    environ: dict | None = None,
) -> str:
    """Picks the first back end (default: $MUJOCO_GL if set, else egl then osmesa) whose probe
    renders, sets MUJOCO_GL (and PYOPENGL_PLATFORM, which PyOpenGL reads) in `environ`
    (default os.environ, so spawned environment processes inherit it) and returns it. Must run
    before this process imports mujoco. Raises GLUnavailable naming every back end tried."""
    environ = os.environ if environ is None else environ
    if backends is None:
        preset = environ.get("MUJOCO_GL")
        backends = (preset,) if preset else GL_BACKENDS
    failures: list[tuple[str, str]] = []
    for backend in backends:
        ok, why = probe(backend)
        if ok:
            environ["MUJOCO_GL"] = backend
            if backend in GL_BACKENDS:
                environ["PYOPENGL_PLATFORM"] = backend
            return backend
        failures.append((backend, why))
    raise GLUnavailable(gl_failure_message(failures))


def close_render_env(env: Any) -> None:
    """Closes a rendering environment and frees its MuJoCo GL contexts now: Safety-Gymnasium's
    close leaves its offscreen viewers to their finalizers, which fail noisily at interpreter
    exit (mujoco.egl is half torn down by then)."""
    try:
        env.close()
    except Exception:  # noqa: BLE001
        pass
    u = getattr(env, "unwrapped", env)
    for holder in (u, getattr(u, "task", None)):
        if holder is None:
            continue
        viewers = list((getattr(holder, "_viewers", None) or {}).values())
        viewer = getattr(holder, "viewer", None)
        if viewer is not None and viewer not in viewers:
            viewers.append(viewer)
        for v in viewers:
            try:
                (getattr(v, "free", None) or v.close)()
            except Exception:  # noqa: BLE001
                pass
        if viewers:
            try:
                holder.viewer = None
                holder._viewers = {}  # noqa: SLF001
            except Exception:  # noqa: BLE001
                pass


# ----- encoding ----------------------------------------------------------------------------


def _av() -> Any:
    try:
        import av  # noqa: PLC0415 - the optional `video` extra
    except ImportError as exc:
        raise VideoUnavailable(
            "--record-video needs PyAV: pip install 'uspc-client[video]' (or av==17.1.0)"
        ) from exc
    return av


def h264_encoder() -> str:
    """The name of the H.264 encoder PyAV's FFmpeg has (libx264), or VideoUnavailable."""
    av = _av()
    for name in ("libx264", "h264"):
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:  # noqa: BLE001 - UnknownCodecError and the like
            continue
    raise VideoUnavailable(f"PyAV {av.__version__}'s FFmpeg has no H.264 encoder (libx264)")


class Mp4Writer:
    """Frames (H x W x 3 uint8 RGB, all the size of the first) in, MP4 (H.264, yuv420p) bytes
    out. An odd width or height loses its last column / row (H.264 4:2:0 needs even ones)."""

    def __init__(self, fps: int = 30, crf: int = 28, preset: str = "veryfast"):
        self._av = _av()
        self._codec = h264_encoder()
        self.fps = int(fps)
        self.crf = crf
        self.preset = preset
        # A file, not memory: +faststart moves the index to the front in a second pass that
        # reopens the output by its name.
        fd, self._path = tempfile.mkstemp(prefix="uspc-video-", suffix=".mp4")
        os.close(fd)
        self._container: Any = None
        self._stream: Any = None
        self.width = self.height = 0
        self._first: tuple[int, ...] = ()
        self.frames = 0

    def _open(self, h: int, w: int) -> None:
        self.width, self.height = w - w % 2, h - h % 2
        if self.width < 2 or self.height < 2:
            raise ValueError(f"a {w} x {h} frame is too small to encode")
        self._container = self._av.open(self._path, mode="w", format="mp4", options={"movflags": "+faststart"})
        s = self._container.add_stream(self._codec, rate=self.fps)
        s.width, s.height, s.pix_fmt = self.width, self.height, "yuv420p"
        s.options = {"crf": str(self.crf), "preset": self.preset}
        self._stream = s

    def add(self, frame: Any) -> None:
        rgb = np.asarray(frame)
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
            raise ValueError(f"a frame must be H x W x 3 (RGB), not {rgb.shape}")
        if self._container is None:
            self._first = rgb.shape[:2]
            self._open(rgb.shape[0], rgb.shape[1])
        if rgb.shape[:2] != self._first:
            raise ValueError(f"a {rgb.shape[1]} x {rgb.shape[0]} frame is not the first's "
                             f"{self._first[1]} x {self._first[0]}")
        rgb = np.ascontiguousarray(rgb[: self.height, : self.width, :3], dtype=np.uint8)
        vf = self._av.VideoFrame.from_ndarray(rgb, format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def finish(self) -> bytes:
        try:
            if self._container is None:
                raise ValueError("no frames to encode")
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None
            with open(self._path, "rb") as f:
                return f.read()
        finally:
            self.discard()

    def discard(self) -> None:
        """Drops what was encoded (and the temporary file)."""
        if self._container is not None:
            try:
                self._container.close()
            except Exception:  # noqa: BLE001
                pass
            self._container = None
        try:
            os.unlink(self._path)
        except OSError:
            pass

    def __del__(self) -> None:
        if getattr(self, "_path", None) and os.path.exists(self._path):
            self.discard()


def encode_mp4(frames: Sequence[Any], fps: int = 30) -> bytes:
    w = Mp4Writer(fps=fps)
    for f in frames:
        w.add(f)
    return w.finish()


def decode_mp4(data: bytes) -> list[np.ndarray]:
    """Every frame of an MP4, as H x W x 3 uint8 RGB (for tests and checks)."""
    av = _av()
    with av.open(io.BytesIO(data), mode="r") as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


# ----- upload --------------------------------------------------------------------------------


# ----- the worker's recorder -----------------------------------------------------------------


@dataclass
class Recording:
    round_env_step: int
    episode: int
    seed: int
    model_version: int = 0
    reward: float = 0.0
    cost: float = 0.0
    steps: int = 0
    data: bytes = b""


_TRANSIENT_NAMES = {"UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED", "UNKNOWN", "INTERNAL"}


class VideoRecorder:
    """The worker's video thread. `submit(round_env_step, seeds)` queues an evaluation round's
    recordings (one episode per seed); `close()` finishes the queued ones (and says what it
    could not). Counts: `uploaded`, `duplicates`, `dropped`."""

    def __init__(self, args: argparse.Namespace, worker_id: str, stop: threading.Event | None = None):
        self.args = args
        self.worker_id = worker_id
        self.stop = stop or threading.Event()
        self.max_steps = int(getattr(args, "record_video_steps", 0) or 0)
        self.size = getattr(args, "video_size", None)
        self._jobs: queue.Queue = queue.Queue()
        self._closing = threading.Event()
        self._abort = threading.Event()
        self.uploaded = self.duplicates = self.dropped = 0
        self.disabled = ""
        self.env: Any = None
        self.client: Any = None
        self.fps = 30
        self._thread = threading.Thread(target=self._main, name="uspc-video", daemon=True)
        self._thread.start()

    # --- queueing ---

    def submit(self, round_env_step: int, seeds: Sequence[int]) -> None:
        if self.disabled:
            return
        if self._jobs.qsize() >= 2:
            # Recording is slower than training here: keep the worker's pace, skip this round.
            self.dropped += len(seeds)
            log.warning("video: still recording earlier rounds; dropped round at env step %d's %d video(s)",
                        round_env_step, len(seeds))
            return
        self._jobs.put((int(round_env_step), list(seeds)))

    def close(self, timeout: float | None = None, abort: bool = False) -> None:
        """Finishes the queued recordings (all of them, or with `abort` only the one under way)
        within `timeout` seconds, then closes the environment and the client."""
        if abort:
            self._abort.set()
        self._closing.set()
        self._jobs.put(None)
        self._thread.join(timeout)
        if self._thread.is_alive():
            self._abort.set()
            log.warning("video: recorder did not finish in %s s; the videos under way are dropped", timeout)
            self._thread.join(10.0)
        if self.uploaded or self.dropped or self.duplicates:
            log.info("video: %d uploaded (%d already stored), %d dropped", self.uploaded, self.duplicates, self.dropped)

    # --- the thread ---

    def _main(self) -> None:
        try:
            try:
                # Now, while the worker starts its own: Safety-Gymnasium builds take seconds.
                self._ensure_env()
            except Exception as err:  # noqa: BLE001 - a broken renderer must not stop training
                self.disabled = f"the recording environment failed to start: {err}"
                log.exception("video: recording disabled: %s", self.disabled)
            while True:
                job = self._jobs.get()
                if job is None:
                    break
                round_env_step, seeds = job
                if self._abort.is_set() or self.disabled:
                    self.dropped += len(seeds)
                    log.warning("video: %d video(s) of the round at env step %d dropped (%s)", len(seeds),
                                round_env_step, self.disabled or "worker stopping")
                    continue
                for k, seed in enumerate(seeds):
                    if self._abort.is_set() or self.disabled:
                        self.dropped += len(seeds) - k
                        log.warning("video: %d video(s) of the round at env step %d dropped (%s)",
                                    len(seeds) - k, round_env_step, self.disabled or "worker stopping")
                        break
                    self._record_and_upload(Recording(round_env_step, k, seed))
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        if self.env is not None:
            close_render_env(self.env)
            self.env = None
        if self.client is not None:
            try:
                self.client.close(timeout=1.0)
            except Exception:  # noqa: BLE001
                pass
            self.client = None

    def _ensure_client(self) -> Any:
        if self.client is None:
            from .client import UspcClient

            self.client = UspcClient(self.args.server, token=self.args.token, tls_ca=self.args.tls_ca,
                                     worker_id=self.worker_id)
        if self.client.run is None:
            self.client.attach(self.args.run)
        return self.client

    def _ensure_env(self) -> Any:
        if self.env is None:
            from .envs import make_env

            kwargs = render_kwargs(self.args.env, self.size, getattr(self.args, "video_camera", None))
            self.env = make_env(self.args.env, **kwargs)
            self.fps = int((getattr(self.env, "metadata", None) or {}).get("render_fps") or 30)
        return self.env

    def _record_and_upload(self, rec: Recording) -> None:
        import grpc

        try:
            self._record(rec)
        except grpc.RpcError as err:
            # Act failed (server away): the episode cannot be played; nothing to resend.
            self.dropped += 1
            log.warning("video: episode %d of the round at env step %d dropped: Act failed (%s: %s)",
                        rec.episode, rec.round_env_step, err.code().name, err.details())
            self._reset_client()
            return
        except _Aborted as err:
            self.dropped += 1
            log.warning("video: episode %d of the round at env step %d dropped: %s", rec.episode,
                        rec.round_env_step, err)
            return
        except VideoUnavailable as err:
            self.disabled = str(err)
            self.dropped += 1
            log.error("video: recording disabled: %s", err)
            return
        except Exception as err:  # noqa: BLE001 - a broken render must not stop training
            self.dropped += 1
            log.exception("video: episode %d of the round at env step %d dropped: %s", rec.episode,
                          rec.round_env_step, err)
            return
        self._upload(rec)

    def _record(self, rec: Recording) -> None:
        from .envs import CostReader, extract_cost

        client = self._ensure_client()
        env = self._ensure_env()
        costs = CostReader(self.args.num_costs, self.args.cost_key, self.args.env)
        writer = Mp4Writer(fps=self.fps)
        obs, _ = env.reset(seed=rec.seed)
        versions: set[int] = set()
        while True:
            if self._abort.is_set():
                writer.discard()
                raise _Aborted("the worker is stopping")
            writer.add(env.render())
            act, version = client.act(np.asarray(obs, dtype=np.float32).reshape(-1), explore=False)
            if not versions:
                rec.model_version = version
            versions.add(version)
            space = env.action_space
            action = np.clip(act, space.low, space.high).reshape(space.shape).astype(space.dtype)
            obs, reward, cost, term, trunc, _ = extract_cost(env.step(action), self.args.cost_key)
            rec.reward += reward
            rec.cost += float(costs(cost)[0])
            rec.steps += 1
            if term or trunc or (self.max_steps and rec.steps >= self.max_steps):
                break
        writer.add(env.render())  # the last state
        rec.data = writer.finish()
        if len(versions) > 1:
            log.info("video: the model changed during episode %d (versions %s); labelled with the first",
                     rec.episode, sorted(versions))

    def _reset_client(self) -> None:
        if self.client is not None:
            try:
                self.client.reconnect()
            except Exception:  # noqa: BLE001
                self.client = None

    def _upload(self, rec: Recording) -> None:
        """PutEpisodeMedia, resent after a lost connection (the server then answers
        duplicate=true if the first one was stored) until --reconnect-timeout."""
        import grpc

        header = pb.MediaHeader(
            run=self.args.run, worker_id=self.worker_id, round_env_step=rec.round_env_step,
            model_version=rec.model_version, episode=rec.episode, content_type=CONTENT_TYPE,
            size=len(rec.data), reward=rec.reward, cost=rec.cost, steps=rec.steps,
        )
        what = f"episode {rec.episode} of the round at env step {rec.round_env_step} ({len(rec.data)} bytes)"
        delay = float(getattr(self.args, "backoff_initial", 0.5))
        deadline = time.monotonic() + float(getattr(self.args, "reconnect_timeout", 300.0))
        attempt = 0
        while True:
            attempt += 1
            try:
                info = self._ensure_client().put_episode_media(header, rec.data)
            except grpc.RpcError as err:
                code = err.code()
                if code == grpc.StatusCode.UNIMPLEMENTED:
                    self.disabled = "the server does not take videos (PutEpisodeMedia is unimplemented)"
                    self.dropped += 1
                    log.error("video: %s dropped: %s; recording disabled", what, self.disabled)
                    return
                if code.name not in _TRANSIENT_NAMES:
                    self.dropped += 1
                    log.error("video: %s dropped: the server refused it (%s: %s)", what, code.name, err.details())
                    return
                if self._abort.is_set() or time.monotonic() + delay > deadline:
                    self.dropped += 1
                    log.error("video: %s dropped after %d attempt(s): %s: %s", what, attempt, code.name, err.details())
                    return
                log.warning("video: upload of %s failed (%s: %s); retrying in %.1f s", what, code.name,
                            err.details(), delay)
                self._abort.wait(delay)
                delay = min(delay * 2, float(getattr(self.args, "backoff_max", 15.0)))
                self._reset_client()
                continue
            if info.duplicate:
                self.duplicates += 1
            self.uploaded += 1
            log.info("video: %s stored as media %d%s (reward %.2f cost %.2f, %d steps, model %d)", what, info.id,
                     " (already stored)" if info.duplicate else "", rec.reward, rec.cost, rec.steps,
                     rec.model_version)
            return


def render_kwargs(env_id: str, size: tuple[int, int] | None = None, camera: str | None = None) -> dict:
    """make_env's arguments for a recording environment: rgb_array, the frame size, and the
    camera (Safety-Gymnasium's default is "track", which follows the agent; "default": the
    environment's own)."""
    kwargs: dict = {"render_mode": "rgb_array"}
    if size:
        kwargs["width"], kwargs["height"] = size
    if camera is None and env_id.startswith("Safety") and ":" not in env_id:
        camera = "track"
    if camera and camera != "default":
        kwargs["camera_name"] = camera
    return kwargs


def parse_size(text: str) -> tuple[int, int]:
    """`WxH` (e.g. 256x256) for --video-size."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT (e.g. 256x256)") from exc
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be 16 to 4096")
    return w, h


def prepare(env_id: str) -> str | None:
    """Checks --record-video can work before the worker starts its environments: the encoder,
    and for MuJoCo a headless GL back end (set in os.environ). Returns the back end (None
    where mujoco is not installed: the environment renders its own way)."""
    h264_encoder()
    # PyOpenGL says at INFO that it has no OpenGL_accelerate: not worth a line in the worker's log.
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    if not mujoco_available():
        return None
    return choose_gl_backend()


# ----- the fixture ---------------------------------------------------------------------------


def make_fixture(path: str, env_id: str = "SafetyPointCircle1-v0", seconds: float = 1.5, seed: int = 1,
                 size: tuple[int, int] = (256, 256)) -> bytes:
    """A short real video of `env_id` under random (seeded) actions, written to `path`."""
    backend = prepare(env_id)
    from .envs import make_env

    env = make_env(env_id, **render_kwargs(env_id, size))
    try:
        fps = int((env.metadata or {}).get("render_fps") or 30)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        w = Mp4Writer(fps=fps)
        for _ in range(max(1, int(round(seconds * fps)))):
            w.add(env.render())
            env.step(env.action_space.sample())
        data = w.finish()
    finally:
        close_render_env(env)
    with open(path, "wb") as f:
        f.write(data)
    print(f"{path}: {len(data)} bytes, {w.frames} frames {w.width}x{w.height} at {fps} fps, "
          f"{h264_encoder()} via PyAV {_av().__version__}, MUJOCO_GL={backend}")
    return data


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m uspc_client.video", description=__doc__.split("\n\n")[0])
    p.add_argument("--fixture", metavar="PATH", required=True, help="write a short real episode video here")
    p.add_argument("--env", default="SafetyPointCircle1-v0")
    p.add_argument("--seconds", type=float, default=1.5)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--size", type=parse_size, default=(256, 256))
    args = p.parse_args(argv)
    try:
        make_fixture(args.fixture, args.env, args.seconds, args.seed, args.size)
    except (GLUnavailable, VideoUnavailable) as err:
        print(err, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
