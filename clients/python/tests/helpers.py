import os
import re
import socket
import subprocess
import sys
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "uspc_client.worker", *args]


def start_worker(*args: str, env: dict | None = None) -> subprocess.Popen:
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.Popen(worker_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=e)


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f"worker did not finish in {timeout} s; output:\n{out}")
    return proc.returncode, out


def wait_for(cond, timeout: float, what: str, interval: float = 0.1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


_PROGRESS = re.compile(
    r" steps (\d+) \(eval \d+\).*server env_steps (\d+) updates \d+; lag (\d+) steps \(max (\d+), limit (\d+)\)"
)


def progress_lines(out: str) -> list[tuple[int, int, int, int, int]]:
    """(steps, acknowledged server env_steps, lag, max lag, limit) of each of the worker's
    progress lines that has an ack."""
    return [tuple(int(g) for g in m.groups()) for m in _PROGRESS.finditer(out)]


def wait_serving(proc: subprocess.Popen, client, timeout: float, log, what: str = "uspc serve") -> None:
    """Polls ListRuns through `client` until the server answers; raises with the server's
    `log()` if it exits or `timeout` passes first. Closes the client."""
    import grpc

    deadline = time.monotonic() + timeout
    try:
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"uspc serve exited with {proc.returncode}\n{log()}")
            try:
                client.list_runs()
                return
            except grpc.RpcError as err:
                if time.monotonic() > deadline:
                    raise AssertionError(f"{what} not ready in {timeout} s ({err.code()})\n{log()}")
                time.sleep(0.2)
    finally:
        client.close()
