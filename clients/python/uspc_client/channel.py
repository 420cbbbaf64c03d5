"""The gRPC channel of a client: the address's scheme (`http://`, `https://`, bare `host:port`),
TLS credentials from a CA certificate (a PEM file or its bytes) and the channel options.
`uspc_client.client` re-exports `open_channel`."""

from __future__ import annotations

import os

import grpc

from .errors import UspcError

# Big enough for a few thousand transitions of a 100-dim observation in one message.
_MAX_MESSAGE = 64 * 1024 * 1024
_CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", _MAX_MESSAGE),
    ("grpc.max_receive_message_length", _MAX_MESSAGE),
    ("grpc.keepalive_time_ms", 30_000),
    ("grpc.keepalive_timeout_ms", 10_000),
]


def _ca_pem(tls_ca: str | os.PathLike | bytes) -> bytes:
    """The CA certificate's PEM bytes, from the bytes themselves or a file."""
    if isinstance(tls_ca, bytes):
        pem = tls_ca
        where = "tls_ca bytes"
    else:
        where = os.fspath(tls_ca)
        try:
            with open(where, "rb") as f:
                pem = f.read()
        except OSError as err:
            raise UspcError(f"reading the TLS CA {where}: {err.strerror or err}") from err
    # gRPC would only fail later, at every handshake, with a vaguer message.
    if b"-----BEGIN CERTIFICATE-----" not in pem:
        raise UspcError(f"{where}: no PEM certificate (`BEGIN CERTIFICATE`)")
    return pem


def open_channel(server: str, tls_ca: str | os.PathLike | bytes | None = None) -> grpc.Channel:
    """A channel to `server`: `https://host:port` is TLS (trusting `tls_ca`, else gRPC's default
    roots), `http://host:port` plaintext, and a bare `host:port` TLS exactly when `tls_ca` is
    given (as `uspc worker --tls-ca` takes it). A CA with `http://` is refused, not ignored: the
    token would travel in clear text."""
    scheme, sep, target = server.partition("://")
    if not sep:
        scheme, target = ("https" if tls_ca is not None else "http"), server
    target = target.rstrip("/")
    if scheme == "http" and tls_ca is None:
        return grpc.insecure_channel(target, options=_CHANNEL_OPTIONS)
    if scheme not in ("http", "https"):
        raise UspcError(f"{server}: the scheme must be http:// or https://")
    if scheme == "http":
        raise UspcError(f"{server}: a TLS CA is given, so the address must be https:// or host:port")
    roots = None if tls_ca is None else _ca_pem(tls_ca)
    creds = grpc.ssl_channel_credentials(root_certificates=roots)
    return grpc.secure_channel(target, creds, options=_CHANNEL_OPTIONS)
