"""Authentication settings, checked in Python with messages that name the flag or field: TLS and
mutual TLS material, the bearer token, and the rule that a server listening beyond loopback
needs TLS unless the operator says ``--insecure``. The transports that use them are the Rust
core's (``bridge/src/auth.rs``): the server's listeners and the clients' session stream.

The wire contract, shared with the Rust server and client (``bridge/src/auth.rs``):

- TLS is chosen by the address scheme: ``grpcs://HOST:PORT``; ``grpc://HOST:PORT`` and
  ``HOST:PORT`` are plaintext;
- the token travels as gRPC metadata ``authorization: Bearer <token>`` on every ``EnvService``
  call; the health service (``grpc.health.v1.Health``) stays open for probes;
- a missing token and a wrong one both get ``UNAUTHENTICATED``, with different messages;
- clients read their defaults from ``GYMWIRE_TLS_CA``, ``GYMWIRE_TLS_CERT``, ``GYMWIRE_TLS_KEY``,
  ``GYMWIRE_TLS_SERVER_NAME``, and ``GYMWIRE_TOKEN`` or ``GYMWIRE_TOKEN_FILE``.
"""

from __future__ import annotations

import ipaddress
import os
import ssl
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from gymwire.errors import InvalidArgument

PathLike = str | os.PathLike

# The Rust server's refusals (bridge/src/auth.rs), which clients and tests match on.
MISSING_TOKEN = (
    "this server requires a bearer token: send metadata authorization: Bearer <token> "
    "(GYMWIRE_TOKEN or GYMWIRE_TOKEN_FILE)"
)
INVALID_TOKEN = "the bearer token is not valid"

CERT_KINDS = ("CERTIFICATE",)
# rustls reads unencrypted keys only, so "ENCRYPTED PRIVATE KEY" is deliberately absent.
KEY_KINDS = ("PRIVATE KEY", "EC PRIVATE KEY", "RSA PRIVATE KEY")


# -- tokens -----------------------------------------------------------------------------------


def check_token(text: str, where: str) -> str:
    """The token in ``text``, surrounding whitespace stripped.

    Args:
        text: the token as given (a file's content, an environment variable, an argument).
        where: names the source in error messages, e.g. ``"token file /etc/gymwire/token"``.

    Raises:
        InvalidArgument: the token is empty or holds characters an HTTP/2 header cannot carry.
    """
    if not isinstance(text, str):
        raise InvalidArgument(f"{where}: the token must be a str, got {type(text).__name__}")
    t = text.strip()
    if not t:
        raise InvalidArgument(f"{where}: the token is empty; expected at least one character")
    bad = next((c for c in t if not ("!" <= c <= "~")), None)
    if bad is not None:
        raise InvalidArgument(
            f"{where}: the token contains {bad!r}; expected printable ASCII without spaces "
            "(it is sent as an HTTP header)"
        )
    return t


def read_token_file(path: PathLike, what: str = "token file") -> str:
    """Reads a token file: its content, surrounding whitespace stripped.

    Raises:
        InvalidArgument: the file cannot be read, is not UTF-8 text, or holds no valid token.
    """
    data = _read(path, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidArgument(f"{what} {os.fspath(path)} is not UTF-8 text") from None
    return check_token(text, f"{what} {os.fspath(path)}")


class Secret(str):
    """A str whose repr hides it, so a token kept in an ``EnvSpec``'s kwargs is not printed."""

    __slots__ = ()

    def __repr__(self) -> str:
        return f"<secret, {len(self)} characters>"


# -- PEM files --------------------------------------------------------------------------------


def _read(path: PathLike, what: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except TypeError:
        raise InvalidArgument(f"{what}: expected a file path, got {type(path).__name__}") from None
    except OSError as e:
        raise InvalidArgument(f"cannot read {what} {os.fspath(path)}: {e.strerror or e}") from None


def check_pem(data: bytes, what: str, kinds: Sequence[str]) -> bytes:
    """Checks that ``data`` holds at least one PEM block of one of ``kinds``.

    Done at startup so that a swapped or truncated file is reported by name rather than as a
    handshake failure later.

    Raises:
        InvalidArgument: no such block; the message names ``what`` and the expected kind.
    """
    if not isinstance(data, bytes):
        raise InvalidArgument(f"{what}: expected the PEM file's bytes, got {type(data).__name__}")
    text = data.decode("ascii", "replace")
    if not any(f"-----BEGIN {k}-----" in text for k in kinds):
        raise InvalidArgument(
            f"{what} holds no PEM block of kind {' or '.join(kinds)}; "
            f"expected a PEM file (-----BEGIN {kinds[0]}-----...)"
        )
    return data


def read_pem(path: PathLike, what: str, kinds: Sequence[str]) -> bytes:
    """Reads a PEM file and checks it holds a block of one of ``kinds`` (see :func:`check_pem`)."""
    return check_pem(_read(path, what), f"{what} {os.fspath(path)}", kinds)


def _no_password() -> bytes:
    # Without a callback OpenSSL would prompt on the terminal and hang a non-interactive server.
    raise InvalidArgument(
        "the key is encrypted; expected an unencrypted PEM private key (the transports cannot decrypt keys)"
    )


def check_key_pair(cert_path: PathLike, key_path: PathLike, what: str) -> None:
    """Checks with the standard ``ssl`` module that the key is the certificate's.

    A transport reports a mismatched pair only as a failed listener (server) or handshake
    (client); this names the files instead.

    Raises:
        InvalidArgument: they are not a usable pair.
    """
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(os.fspath(cert_path), os.fspath(key_path), password=_no_password)
    except InvalidArgument as e:
        raise InvalidArgument(f"{what} key {os.fspath(key_path)}: {e}") from None
    except ssl.SSLError as e:
        raise InvalidArgument(
            f"{what} certificate {os.fspath(cert_path)} and key {os.fspath(key_path)} are not a usable pair "
            f"({e.reason or e}); expected a PEM certificate chain and the private key it was issued for"
        ) from None


def check_ca(data: bytes, what: str) -> bytes:
    """Checks that ``data`` holds CA certificates ``ssl`` can parse (catches truncated files)."""
    check_pem(data, what, CERT_KINDS)
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_verify_locations(cadata=data.decode("ascii", "replace"))
    except ssl.SSLError as e:
        raise InvalidArgument(f"{what} is not a valid PEM certificate ({e.reason or e})") from None
    return data


@dataclass(frozen=True)
class ServerTls:
    """A server's TLS material: its certificate chain and key, and for mutual TLS the CA that
    signs the clients' certificates. All PEM bytes."""

    cert: bytes
    key: bytes = field(repr=False)
    client_ca: bytes | None = None


def server_tls_from_bytes(cert: bytes | None, key: bytes | None, client_ca: bytes | None) -> ServerTls | None:
    """Validates :class:`~gymwire.service.ServerOptions`' TLS fields; ``None`` for plaintext.

    Raises:
        InvalidArgument: only one of cert/key, a client CA without them, or a field that holds
            no PEM block of the expected kind.
    """
    if cert is None and key is None:
        if client_ca is not None:
            raise InvalidArgument(
                "tls_client_ca was given without tls_cert/tls_key; mutual TLS needs the server's own "
                "certificate and key too"
            )
        return None
    if cert is None:
        raise InvalidArgument("tls_key was given without tls_cert; pass both the PEM certificate chain and its key")
    if key is None:
        raise InvalidArgument("tls_cert was given without tls_key; pass both the PEM certificate chain and its key")
    check_pem(cert, "tls_cert", CERT_KINDS)
    check_pem(key, "tls_key", KEY_KINDS)
    if client_ca is not None:
        check_ca(client_ca, "tls_client_ca")
    return ServerTls(cert, key, client_ca)


def load_server_tls(cert: PathLike, key: PathLike, client_ca: PathLike | None) -> ServerTls:
    """Reads and checks ``--tls-cert``, ``--tls-key`` and ``--tls-client-ca``.

    Raises:
        InvalidArgument: a file is unreadable, is not PEM of the expected kind, or the key is not
            the certificate's; the message names the file.
    """
    cert_pem = read_pem(cert, "TLS certificate", CERT_KINDS)
    key_pem = read_pem(key, "TLS key", KEY_KINDS)
    check_key_pair(cert, key, "TLS")
    ca_pem = None
    if client_ca is not None:
        ca_pem = check_ca(_read(client_ca, "client CA"), f"client CA {os.fspath(client_ca)}")
    return ServerTls(cert_pem, key_pem, ca_pem)


# -- the listen rule --------------------------------------------------------------------------


def listen_host(listen: str) -> str | None:
    """The host part of a listen address (brackets removed); ``None`` for a Unix socket.

    Raises:
        InvalidArgument: not ``HOST:PORT``, ``[IPV6]:PORT`` or ``unix:PATH``.
    """
    if listen.startswith(("unix:", "unix-abstract:")):
        return None
    expected = "expected HOST:PORT, e.g. 127.0.0.1:50051 or [::1]:50051"
    if listen.startswith("["):
        host, sep, port = listen[1:].partition("]:")
        if not sep:
            raise InvalidArgument(f"listen address {listen!r}: {expected}")
    else:
        host, sep, port = listen.rpartition(":")
        if not sep or ":" in host:
            raise InvalidArgument(f"listen address {listen!r}: {expected} (IPv6 addresses go in brackets)")
    if not port.isdigit():
        raise InvalidArgument(f"listen address {listen!r}: the port {port!r} is not a number; {expected}")
    return host


def is_loopback(host: str) -> bool:
    """Whether ``host`` reaches only this machine: ``localhost``, 127.0.0.0/8, ``::1`` (and
    IPv4-mapped loopback). ``0.0.0.0``, ``::`` and an empty host mean every interface."""
    if host.lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False  # a host name other hosts may resolve to a reachable interface
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def check_listen(listen: str, tls: bool, insecure: bool) -> None:
    """Refuses a plaintext server on an address other hosts can reach, unless ``insecure``.

    A Unix socket is reachable only through the file system, so it counts as local.

    Raises:
        InvalidArgument: the address is malformed, or it is not loopback and neither ``tls`` nor
            ``insecure`` is set; the message says why and what to pass.
    """
    host = listen_host(listen)
    if tls or insecure or host is None or is_loopback(host):
        return
    raise InvalidArgument(
        f"listening on {listen} without TLS would let anyone on the network drive this env; "
        "pass --tls-cert/--tls-key (see `gymwire tls init`), or --insecure to accept that"
    )


# -- client side ------------------------------------------------------------------------------


def parse_address(address: str) -> tuple[str, bool]:
    """``(HOST:PORT, tls)`` of a client address.

    Raises:
        InvalidArgument: an unknown scheme or no ``HOST:PORT``.
    """
    if not isinstance(address, str):
        raise InvalidArgument(f"address must be a str such as grpc://HOST:PORT, got {type(address).__name__}")
    for scheme, tls in (("grpcs://", True), ("grpc://", False)):  # noqa: B007 - tls is read after the break
        if address.startswith(scheme):
            authority = address[len(scheme):].rstrip("/")
            break
    else:
        if "://" in address:
            raise InvalidArgument(
                f"address {address!r}: expected grpc://HOST:PORT (plaintext), grpcs://HOST:PORT (TLS) or HOST:PORT"
            )
        authority, tls = address, False
    if not authority:
        raise InvalidArgument(f"address {address!r} has no HOST:PORT")
    return authority, tls


def _env(name: str) -> str | None:
    # An empty variable counts as unset, as on the Rust side (`FOO= cmd` clears a default).
    return os.environ.get(name) or None


@dataclass(frozen=True)
class ClientAuth:
    """What a client sends: TLS material (PEM bytes) when ``tls``, and the token if any."""

    target: str
    tls: bool
    ca: bytes | None = None
    cert: bytes | None = None
    key: bytes | None = field(default=None, repr=False)
    server_name: str | None = None
    token: str | None = field(default=None, repr=False)


def resolve_client_auth(
    address: str,
    *,
    tls_ca: PathLike | None = None,
    tls_cert: PathLike | None = None,
    tls_key: PathLike | None = None,
    token: str | None = None,
    tls_server_name: str | None = None,
) -> ClientAuth:
    """Combines the arguments with the ``GYMWIRE_*`` environment variables (an argument wins)
    and reads the files.

    TLS settings apply to ``grpcs://`` addresses; passing them explicitly with a plaintext
    address is an error (they would be ignored), while the environment's are ignored there so a
    shell that sets them can still reach a local plaintext server. The token goes to both.

    Raises:
        InvalidArgument: a bad address, ``grpcs://`` without a CA, a certificate without its key
            (or the reverse), an unreadable or invalid file, an invalid token.
    """
    target, tls = parse_address(address)
    if token is not None:
        bearer: str | None = check_token(token, "token")
    elif _env("GYMWIRE_TOKEN") is not None:
        bearer = check_token(os.environ["GYMWIRE_TOKEN"], "GYMWIRE_TOKEN")
    elif _env("GYMWIRE_TOKEN_FILE") is not None:
        bearer = read_token_file(os.environ["GYMWIRE_TOKEN_FILE"], "token file (GYMWIRE_TOKEN_FILE)")
    else:
        bearer = None
    if not tls:
        given = [n for n, v in (("tls_ca", tls_ca), ("tls_cert", tls_cert), ("tls_key", tls_key),
                                ("tls_server_name", tls_server_name)) if v is not None]
        if given:
            raise InvalidArgument(
                f"{', '.join(given)} given, but {address!r} is a plaintext address; "
                f"use grpcs://{target} to connect with TLS"
            )
        return ClientAuth(target, False, token=bearer)

    def pick(arg: Any, name: str, var: str) -> tuple[Any, str]:
        return (arg, name) if arg is not None else (_env(var), var)

    ca_path, ca_src = pick(tls_ca, "tls_ca", "GYMWIRE_TLS_CA")
    cert_path, cert_src = pick(tls_cert, "tls_cert", "GYMWIRE_TLS_CERT")
    key_path, key_src = pick(tls_key, "tls_key", "GYMWIRE_TLS_KEY")
    name, _ = pick(tls_server_name, "tls_server_name", "GYMWIRE_TLS_SERVER_NAME")
    if ca_path is None:
        raise InvalidArgument(
            f"{address} uses TLS but no CA certificate was given to verify the server: pass tls_ca=PATH "
            "or set GYMWIRE_TLS_CA to the PEM file of the CA that signed the server's certificate"
        )
    if cert_path is not None and key_path is None:
        raise InvalidArgument(
            f"a client certificate was given ({cert_src}) without its key; pass tls_key=PATH or set GYMWIRE_TLS_KEY"
        )
    if key_path is not None and cert_path is None:
        raise InvalidArgument(
            f"a client key was given ({key_src}) without its certificate; pass tls_cert=PATH or set GYMWIRE_TLS_CERT"
        )
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise InvalidArgument(f"tls_server_name must be a non-empty host name, got {name!r}")
    ca = check_ca(_read(ca_path, f"CA certificate ({ca_src})"), f"CA certificate {os.fspath(ca_path)} ({ca_src})")
    cert = key = None
    if cert_path is not None:
        cert = read_pem(cert_path, f"client certificate ({cert_src})", CERT_KINDS)
        key = read_pem(key_path, f"client key ({key_src})", KEY_KINDS)
        check_key_pair(cert_path, key_path, "client")
    return ClientAuth(target, True, ca, cert, key, name.strip() if name else None, bearer)
