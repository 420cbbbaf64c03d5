"""TLS end to end: the real `uspc serve --tls-cert/--tls-key --token` (USPC_BIN) on loopback,
`UspcClient(..., tls_ca=...)` and `uspc-worker --tls-ca` against it, and the clients that must
be refused. The certificates are the committed test fixtures in fixtures/tls/ (generate.sh)."""

from __future__ import annotations

import os
import signal
import ssl
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import grpc
import pytest

from helpers import finish, free_port, start_worker, wait_serving
from uspc_client import UspcClient, UspcError

USPC_BIN = os.environ.get("USPC_BIN")
TLS = Path(__file__).resolve().parent / "fixtures" / "tls"
CA, OTHER_CA = TLS / "ca.pem", TLS / "other-ca.pem"
# At least 16 bytes: `uspc serve` refuses shorter tokens without --allow-short-token.
TOKEN = "tls-test-token-0123456789"

needs_server = pytest.mark.skipif(not USPC_BIN, reason="USPC_BIN is not set: the TLS tests need the uspc server binary")


class TlsServer:
    """`uspc serve` with TLS on both ports and a token, on free loopback ports."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.grpc_port, self.http_port = free_port(), free_port()
        while self.http_port == self.grpc_port:
            self.http_port = free_port()
        self.log_path = tmp / "server.log"
        cmd = [
            USPC_BIN, "serve",
            "--grpc", f"127.0.0.1:{self.grpc_port}", "--http", f"127.0.0.1:{self.http_port}",
            "--db", str(tmp / "uspc.db"), "--data-dir", str(tmp / "data"),
            "--tls-cert", str(TLS / "server.pem"), "--tls-key", str(TLS / "server-key.pem"),
            "--token", TOKEN,
        ]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 60.0) -> None:
        client = UspcClient(self.https, token=TOKEN, tls_ca=CA, timeout=2.0)
        wait_serving(self.proc, client, timeout, self.log, what="TLS server")

    @property
    def https(self) -> str:
        return f"https://127.0.0.1:{self.grpc_port}"

    def log(self) -> str:
        return "---- server log ----\n" + self.log_path.read_text(errors="replace")[-8000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._log.close()


@pytest.fixture
def tls_server(tmp_path):
    s = TlsServer(tmp_path)
    try:
        s.wait_ready()
        yield s
    finally:
        s.stop()


@needs_server
@pytest.mark.parametrize(
    "address, tls_ca",
    [
        pytest.param("https://127.0.0.1:{port}", CA, id="https, CA as a Path"),
        pytest.param("https://localhost:{port}", str(CA), id="https by host name, CA as a str"),
        pytest.param("127.0.0.1:{port}", CA.read_bytes(), id="bare host:port with CA bytes means TLS"),
    ],
)
def test_a_client_trusting_the_ca_creates_and_reads_a_run(tls_server, address, tls_ca):
    import gymnasium

    from uspc_client import env_spec_from_spaces

    Box = gymnasium.spaces.Box
    spec = env_spec_from_spaces(Box(-1, 1, (2,)), Box(-1, 1, (1,)), num_costs=1, cost_limits=[25.0],
                                episode_len=10, name="tls")
    c = UspcClient(address.format(port=tls_server.grpc_port), token=TOKEN, tls_ca=tls_ca)
    try:
        run = c.create_run("tls-run", "td3", spec, get_if_exists=True)
        assert c.get_run().name == run.name == "tls-run"
    finally:
        c.close()


@needs_server
@pytest.mark.parametrize(
    "address, tls_ca, token, code",
    [
        pytest.param("https://127.0.0.1:{port}", None, TOKEN, grpc.StatusCode.UNAVAILABLE, id="default roots only"),
        pytest.param("https://127.0.0.1:{port}", OTHER_CA, TOKEN, grpc.StatusCode.UNAVAILABLE, id="another CA"),
        pytest.param("127.0.0.1:{port}", None, TOKEN, grpc.StatusCode.UNAVAILABLE, id="plaintext to the TLS port"),
        pytest.param("https://127.0.0.1:{port}", CA, "wrong", grpc.StatusCode.UNAUTHENTICATED, id="CA, wrong token"),
        pytest.param("https://127.0.0.1:{port}", CA, None, grpc.StatusCode.UNAUTHENTICATED, id="CA, no token"),
    ],
)
def test_clients_without_trust_or_token_are_refused(tls_server, address, tls_ca, token, code):
    c = UspcClient(address.format(port=tls_server.grpc_port), token=token, tls_ca=tls_ca, timeout=5.0)
    try:
        with pytest.raises(grpc.RpcError) as err:
            c.list_runs()
        assert err.value.code() == code, err.value.details()
    finally:
        c.close()


@pytest.mark.parametrize(
    "address, tls_ca, says",
    [
        pytest.param("127.0.0.1:1", TLS / "missing.pem", "missing.pem", id="missing CA file"),
        pytest.param("127.0.0.1:1", TLS / "generate.sh", "generate.sh", id="CA file without a certificate"),
        pytest.param("127.0.0.1:1", b"not pem", "tls_ca bytes", id="CA bytes without a certificate"),
        pytest.param("http://127.0.0.1:1", CA, "https://", id="CA with an http:// address"),
    ],
)
def test_unusable_tls_settings_fail_at_construction(address, tls_ca, says):
    with pytest.raises(UspcError, match=says.replace(".", r"\.")):
        UspcClient(address, tls_ca=tls_ca)


@needs_server
def test_the_worker_streams_over_tls_with_its_ca_flag(tls_server, tmp_path):
    steps = 120
    args = ["--server", f"127.0.0.1:{tls_server.grpc_port}", "--run", "tls-worker",
            "--env", "uspc_client.cost_envs:Toy1dCost-v0", "--cost-limit", "0.1", "--algo", "td3",
            "--steps", str(steps), "--num-envs", "2", "--eval-every", "0", "--batch-size", "16", "--threads"]
    rc, out = finish(start_worker(*args, env={"USPC_TLS_CA": str(CA), "USPC_TOKEN": TOKEN}), 300)
    assert rc == 0, f"worker exited {rc}\n{out}\n{tls_server.log()}"
    c = UspcClient(tls_server.https, token=TOKEN, tls_ca=CA)
    try:
        assert c.get_run("tls-worker").env_steps == steps
    finally:
        c.close()


@needs_server
def test_the_dashboard_answers_over_https_with_the_same_certificate(tls_server):
    url = f"https://localhost:{tls_server.http_port}/healthz"
    trusting = ssl.create_default_context(cafile=str(CA))
    with urllib.request.urlopen(url, context=trusting, timeout=10) as r:
        assert r.status == 200 and r.read().strip() == b"ok"
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url, context=ssl.create_default_context(cafile=str(OTHER_CA)), timeout=10)


def test_the_worker_refuses_an_unreadable_ca_file_at_start():
    rc, out = finish(start_worker("--server", "127.0.0.1:1", "--run", "x", "--env", "uspc_client.cost_envs:Toy1dCost-v0",
                                  "--tls-ca", str(TLS / "missing.pem")), 60)
    assert rc == 2, out
    assert "--tls-ca" in out and "missing.pem" in out, out


@needs_server
def test_the_worker_stops_at_start_when_it_does_not_trust_the_certificate(tls_server):
    args = ["--server", f"127.0.0.1:{tls_server.grpc_port}", "--run", "untrusted",
            "--env", "uspc_client.cost_envs:Toy1dCost-v0", "--cost-limit", "0.1", "--algo", "td3",
            "--steps", "10", "--tls-ca", str(OTHER_CA)]
    # Without the check it would retry for --reconnect-timeout (300 s) and miss this bound.
    rc, out = finish(start_worker(*args, env={"USPC_TOKEN": TOKEN}), 120)
    assert rc == 1, out
    assert "certificate is not trusted" in out, out
