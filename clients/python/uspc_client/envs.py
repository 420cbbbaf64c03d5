"""Environments for the worker: construction, the cost of a step, and a pool of environments
that step in parallel and reset in the background.

Each environment lives in its own process (or thread, with `use_threads`), so a slow reset
(Safety-Gymnasium's navigation tasks rebuild their MuJoCo model, ~1.6 s) overlaps with the
other environments' steps: the worker only ever asks for actions for the environments that
have an observation ready.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import queue
import signal
import threading
import time
import traceback
import warnings
from typing import Any

import numpy as np

__all__ = ["make_env", "extract_cost", "CostReader", "EnvPool", "EnvError"]


def make_env(env_id: str, **kwargs: Any) -> Any:
    """`safety_gymnasium.make` for Safety-Gymnasium ids (`Safety...`), else `gymnasium.make`
    (which also takes `module:EnvId` to import a module that registers the environment). This
    package's own environments (Toy1dCost-v0, PendulumCost-v1) are known by their plain ids,
    so experiment files, whose env names cannot hold a colon, can name them."""
    if env_id.startswith("Safety") and ":" not in env_id:
        try:
            sg = importlib.import_module("safety_gymnasium")
        except ImportError as exc:
            raise RuntimeError(
                f"{env_id} is a Safety-Gymnasium environment; install safety-gymnasium "
                f"(pip install safety-gymnasium==1.0.0, Python 3.10): {exc}"
            ) from exc
        return sg.make(env_id, **kwargs)
    import gymnasium

    importlib.import_module("uspc_client.cost_envs")
    return gymnasium.make(env_id, **kwargs)


def extract_cost(result: tuple, cost_key: str = "cost") -> tuple[Any, float, Any, bool, bool, dict]:
    """Splits a step's result into (obs, reward, cost, terminated, truncated, info).

    Safety-Gymnasium returns (obs, reward, cost, terminated, truncated, info); a plain Gymnasium
    environment returns (obs, reward, terminated, truncated, info) and its cost is read from
    `info[cost_key]`. `cost` is None when the environment reports none."""
    if len(result) == 6:
        obs, reward, cost, terminated, truncated, info = result
    elif len(result) == 5:
        obs, reward, terminated, truncated, info = result
        cost = info.get(cost_key) if isinstance(info, dict) else None
    else:
        raise ValueError(
            f"env.step returned a {len(result)}-tuple; expected Gymnasium's 5-tuple or "
            f"Safety-Gymnasium's 6-tuple"
        )
    return obs, float(reward), cost, bool(terminated), bool(truncated), info


class CostReader:
    """Turns a step's cost (scalar, vector or None) into `num_costs` float32 values; an
    environment that reports no cost counts 0 and is warned about once."""

    def __init__(self, num_costs: int = 1, cost_key: str = "cost", env_id: str = ""):
        self.num_costs = int(num_costs)
        self.cost_key = cost_key
        self.env_id = env_id
        self.warned = False

    def __call__(self, cost: Any) -> np.ndarray:
        if cost is None:
            if not self.warned:
                self.warned = True
                warnings.warn(
                    f"environment {self.env_id or '?'} reports no cost (neither a 6-tuple step nor "
                    f"info[{self.cost_key!r}]); counting cost 0 (set --cost-key if it uses another key)",
                    UserWarning,
                    stacklevel=2,
                )
            return np.zeros(self.num_costs, dtype=np.float32)
        arr = np.asarray(cost, dtype=np.float32).reshape(-1)
        if arr.size == 1 and self.num_costs > 1:
            raise ValueError(f"environment reports one cost but the run has {self.num_costs} constraints")
        if arr.size != self.num_costs:
            raise ValueError(f"environment reports {arr.size} costs but the run has {self.num_costs} constraints")
        return arr


def _cost_value(cost: Any) -> Any:
    if cost is None:
        return None
    return np.asarray(cost, dtype=np.float32).reshape(-1)


def _env_main(conn: Any, env_id: str, env_kwargs: dict, cost_key: str, in_thread: bool) -> None:
    """The loop of one environment: answers ("reset", seed) and ("step", action) commands."""
    if not in_thread:
        # Ctrl-C is the worker's to handle: it closes the pool itself.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        env = make_env(env_id, **env_kwargs)
        spec = getattr(env, "spec", None)
        conn.send(("spaces", env.observation_space, env.action_space, getattr(spec, "max_episode_steps", None)))
    except BaseException:  # noqa: BLE001 - reported to the worker
        conn.send(("error", traceback.format_exc()))
        return
    try:
        while True:
            cmd = conn.recv()
            if cmd[0] == "reset":
                obs, _info = env.reset(seed=cmd[1])
                conn.send(("reset", np.asarray(obs, dtype=np.float32).reshape(-1)))
            elif cmd[0] == "step":
                action = np.asarray(cmd[1]).reshape(env.action_space.shape).astype(env.action_space.dtype)
                obs, reward, cost, term, trunc, _info = extract_cost(env.step(action), cost_key)
                conn.send(("step", np.asarray(obs, dtype=np.float32).reshape(-1), reward, _cost_value(cost), term, trunc))
            elif cmd[0] == "close":
                break
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    except BaseException:  # noqa: BLE001 - reported to the worker
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:  # noqa: BLE001
            pass
    finally:
        try:
            env.close()
        except Exception:  # noqa: BLE001
            pass


class _QueueConn:
    """One end of a thread 'pipe' with multiprocessing.Connection's send/recv/poll."""

    def __init__(self, inbox: queue.Queue, outbox: queue.Queue):
        self._in = inbox
        self._out = outbox
        self._peek: list[Any] = []

    def send(self, obj: Any) -> None:
        self._out.put(obj)

    def recv(self) -> Any:
        if self._peek:
            return self._peek.pop()
        return self._in.get()

    def poll(self, timeout: float = 0.0) -> bool:
        if self._peek:
            return True
        try:
            self._peek.append(self._in.get(timeout=timeout) if timeout > 0 else self._in.get_nowait())
            return True
        except queue.Empty:
            return False

    def close(self) -> None:
        pass


class EnvError(RuntimeError):
    pass


class EnvPool:
    """N environments, each in its own process (spawned, so safe beside gRPC's threads) or
    thread. Commands are asynchronous: `send_reset`/`send_step`, then `ready`/`recv`."""

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        *,
        cost_key: str = "cost",
        env_kwargs: dict | None = None,
        use_threads: bool = False,
        start_timeout: float = 300.0,
    ):
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.use_threads = use_threads
        self._conns: list[Any] = []
        self._workers: list[Any] = []
        ctx = mp.get_context("spawn")
        for _ in range(self.num_envs):
            if use_threads:
                a, b = queue.Queue(), queue.Queue()
                parent, child = _QueueConn(a, b), _QueueConn(b, a)
                w: Any = threading.Thread(
                    target=_env_main, args=(child, env_id, env_kwargs or {}, cost_key, True), daemon=True
                )
            else:
                parent, child = ctx.Pipe()
                w = ctx.Process(target=_env_main, args=(child, env_id, env_kwargs or {}, cost_key, False), daemon=True)
            w.start()
            self._conns.append(parent)
            self._workers.append(w)
        self.observation_space = self.action_space = self.max_episode_steps = None
        deadline = time.monotonic() + start_timeout
        for i in range(len(self._conns)):
            msg = self._recv_within(i, deadline)
            if msg[0] == "error":
                self.close()
                raise EnvError(f"environment {env_id} failed to start:\n{msg[1]}")
            _, self.observation_space, self.action_space, self.max_episode_steps = msg

    def _recv_within(self, i: int, deadline: float) -> Any:
        while not self._conns[i].poll(0.1):
            if not self._alive(i):
                raise EnvError(f"environment process {i} exited")
            if time.monotonic() > deadline:
                raise EnvError(f"environment {i} did not answer in time")
        return self._conns[i].recv()

    def _alive(self, i: int) -> bool:
        return self._workers[i].is_alive()

    def send_reset(self, i: int, seed: int | None = None) -> None:
        self._conns[i].send(("reset", seed))

    def send_step(self, i: int, action: np.ndarray) -> None:
        self._conns[i].send(("step", action))

    def ready(self, i: int, timeout: float = 0.0) -> bool:
        return bool(self._conns[i].poll(timeout))

    def recv(self, i: int, timeout: float = 600.0) -> Any:
        msg = self._recv_within(i, time.monotonic() + timeout)
        if msg[0] == "error":
            raise EnvError(f"environment {i} failed:\n{msg[1]}")
        return msg

    def close(self, timeout: float = 5.0) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except Exception:  # noqa: BLE001
                pass
        deadline = time.monotonic() + timeout
        for w in self._workers:
            w.join(timeout=max(0.0, deadline - time.monotonic()))
            if not self.use_threads and w.is_alive():
                w.terminate()
                w.join(timeout=1.0)
        for conn in self._conns:
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass
        self._conns, self._workers = [], []
