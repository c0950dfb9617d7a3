"""Authenticated transports: the bearer token, TLS and mutual TLS, the non-loopback rule, and the
clear errors for every bad setting, on ``serve()``, ``gymwire-serve`` and the clients.

The certificates are made here with ``cryptography``: a CA, a server certificate for localhost
and 127.0.0.1, a client certificate from the same CA, and a second, untrusted CA with a client
certificate of its own.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from grpc_health.v1 import health_pb2, health_pb2_grpc

import gymwire
from gymwire import auth, errors
from gymwire.server import serve
from gymwire.service import ServerOptions
from gymwire.v1 import env_pb2, service_pb2, service_pb2_grpc

ENV = "CartPole-v1"  # cheap to make: the tests are about the transport
TOKEN = "s3cret-token_0123"
SERVE = Path(sys.executable).with_name("gymwire-serve")
GYMWIRE_VARS = ("GYMWIRE_TLS_CA", "GYMWIRE_TLS_CERT", "GYMWIRE_TLS_KEY", "GYMWIRE_TLS_SERVER_NAME", "GYMWIRE_TOKEN",
                "GYMWIRE_TOKEN_FILE")


@pytest.fixture(autouse=True)
def _clean_env_and_deadline(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Each test sees none of the GYMWIRE_* variables unless it sets them, and fails rather than
    hangs if a connection never settles (grpc's blocking waits let the signal through)."""
    for v in GYMWIRE_VARS:
        monkeypatch.delenv(v, raising=False)

    def expire(*_: object) -> None:
        raise TimeoutError("the test took longer than 60 s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(60)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# -- certificates -------------------------------------------------------------------------------


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _make_ca(cn: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _make_leaf(ca: tuple[x509.Certificate, ec.EllipticCurvePrivateKey], cn: str, sans: list[x509.GeneralName],
               usage: x509.ObjectIdentifier) -> tuple[bytes, bytes]:
    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    )
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM), _key_pem(key)


@dataclass(frozen=True)
class Pki:
    """Paths of the PEM files, and the bytes of the server's."""

    dir: Path
    ca: Path
    server_cert: Path
    server_key: Path
    localhost_cert: Path  # names only DNS:localhost, for the server-name override
    localhost_key: Path
    client_cert: Path
    client_key: Path
    untrusted_ca: Path
    untrusted_cert: Path
    untrusted_key: Path

    def read(self, name: str) -> bytes:
        return getattr(self, name).read_bytes()


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    ca = _make_ca("gymwire test CA")
    other = _make_ca("untrusted CA")
    server = _make_leaf(ca, "gymwire server", [x509.DNSName("localhost"),
                                               x509.IPAddress(ipaddress.ip_address("127.0.0.1"))],
                        ExtendedKeyUsageOID.SERVER_AUTH)
    localhost = _make_leaf(ca, "localhost only", [x509.DNSName("localhost")], ExtendedKeyUsageOID.SERVER_AUTH)
    client = _make_leaf(ca, "gymwire client", [], ExtendedKeyUsageOID.CLIENT_AUTH)
    untrusted = _make_leaf(other, "untrusted client", [], ExtendedKeyUsageOID.CLIENT_AUTH)
    files = {
        "ca.pem": ca[0].public_bytes(serialization.Encoding.PEM),
        "server.pem": server[0], "server.key": server[1],
        "localhost.pem": localhost[0], "localhost.key": localhost[1],
        "client.pem": client[0], "client.key": client[1],
        "untrusted-ca.pem": other[0].public_bytes(serialization.Encoding.PEM),
        "untrusted.pem": untrusted[0], "untrusted.key": untrusted[1],
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    return Pki(d, d / "ca.pem", d / "server.pem", d / "server.key", d / "localhost.pem", d / "localhost.key",
               d / "client.pem", d / "client.key", d / "untrusted-ca.pem", d / "untrusted.pem", d / "untrusted.key")


@contextmanager
def serving(listen: str = "127.0.0.1:0", **options: object) -> Iterator[int]:
    """Serves the cheap env with ``options``; yields the port."""
    server = serve(ENV, listen, ServerOptions(**options))  # type: ignore[arg-type]
    try:
        yield server.port
    finally:
        server.stop(grace=1)


def _tls(pki: Pki, mutual: bool = False, cert: str = "server_cert", key: str = "server_key") -> dict[str, object]:
    return {"tls_cert": pki.read(cert), "tls_key": pki.read(key), "tls_client_ca": pki.read("ca") if mutual else None}


def _works(env: gymwire.RemoteEnv) -> None:
    """reset and step answer with observations of the served env."""
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (4,)
        obs, reward, *_ = env.step(0)
        assert obs.shape == (4,) and reward == 1.0
    finally:
        env.close()


# -- bearer token -------------------------------------------------------------------------------


def test_token_server_refuses_a_client_without_a_token() -> None:
    with serving(token=TOKEN) as port:
        with pytest.raises(errors.Unauthenticated, match="requires a bearer token: send metadata authorization"):
            gymwire.RemoteEnv(f"grpc://127.0.0.1:{port}")


def test_token_server_refuses_a_wrong_token() -> None:
    with serving(token=TOKEN) as port:
        with pytest.raises(errors.Unauthenticated, match="the bearer token is not valid"):
            gymwire.RemoteEnv(f"127.0.0.1:{port}", token="not-the-token")


def test_token_server_accepts_the_right_token_on_stream_and_vector_clients() -> None:
    with serving(token=TOKEN) as port:
        _works(gymwire.RemoteEnv(f"grpc://127.0.0.1:{port}", token=TOKEN))
        vec = gymwire.RemoteVectorEnv(f"grpc://127.0.0.1:{port}", 2, token=TOKEN)
        obs, _ = vec.reset(seed=1)
        assert obs.shape == (2, 4)
        vec.step(np.zeros(2, np.int64))
        vec.close()


def test_every_env_service_rpc_needs_the_token_and_health_does_not() -> None:
    with serving(token=TOKEN) as port:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = service_pb2_grpc.EnvServiceStub(channel)
            calls = {
                "Handshake": lambda md: stub.Handshake(env_pb2.HandshakeRequest(), metadata=md, timeout=10),
                "OpenSession": lambda md: stub.OpenSession(env_pb2.OpenRequest(), metadata=md, timeout=10),
                "Call": lambda md: stub.Call(service_pb2.CallRequest(session_id="p1"), metadata=md, timeout=10),
                "CloseSession": lambda md: stub.CloseSession(service_pb2.CloseSessionRequest(session_id="p1"),
                                                             metadata=md, timeout=10),
                "Session": lambda md: next(stub.Session(iter([]), metadata=md, timeout=10)),
            }
            for name, call in calls.items():
                for md, message in [((), auth.MISSING_TOKEN), ((("authorization", "Basic abc"),), auth.MISSING_TOKEN),
                                    ((("authorization", "Bearer nope"),), auth.INVALID_TOKEN)]:
                    with pytest.raises(grpc.RpcError) as e:
                        call(md)
                    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED, name
                    assert e.value.details() == message, name
            good = (("authorization", f"Bearer {TOKEN}"),)
            assert stub.Handshake(env_pb2.HandshakeRequest(), metadata=good, timeout=10).spec.id == ENV
            sid = stub.OpenSession(env_pb2.OpenRequest(), metadata=good, timeout=10).session_id
            reply = stub.Call(service_pb2.CallRequest(session_id=sid, request=service_pb2.SessionRequest(
                reset=env_pb2.ResetRequest(seed=3))), metadata=good, timeout=10)
            assert reply.WhichOneof("kind") == "reset"
            stub.CloseSession(service_pb2.CloseSessionRequest(session_id=sid), metadata=good, timeout=10)
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert health.status == health_pb2.HealthCheckResponse.SERVING


def test_the_token_comes_from_the_environment_and_an_argument_wins(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(f"\n  {TOKEN}\n")
    with serving(token=TOKEN) as port:
        address = f"127.0.0.1:{port}"
        monkeypatch.setenv("GYMWIRE_TOKEN_FILE", str(token_file))
        _works(gymwire.RemoteEnv(address))
        monkeypatch.setenv("GYMWIRE_TOKEN", "wrong-from-env")  # GYMWIRE_TOKEN beats the file
        with pytest.raises(errors.Unauthenticated, match="not valid"):
            gymwire.RemoteEnv(address)
        _works(gymwire.RemoteEnv(address, token=TOKEN))


def test_a_remote_envs_spec_makes_a_copy_with_the_token_and_does_not_print_it() -> None:
    with serving(token=TOKEN) as port:
        env = gymwire.RemoteEnv(f"127.0.0.1:{port}", token=TOKEN)
        assert TOKEN not in repr(env.spec)
        _works(env.spec.make())
        env.close()


@pytest.mark.parametrize(
    ("token", "message"),
    [("", "the token is empty"), ("  \n", "the token is empty"), ("two words", "printable ASCII without spaces"),
     ("caf\u00e9", "printable ASCII without spaces")],
)
def test_bad_tokens_are_refused_by_server_and_client(token: str, message: str) -> None:
    with pytest.raises(errors.InvalidArgument, match=message):
        serve(ENV, "127.0.0.1:0", ServerOptions(token=token))
    with pytest.raises(errors.InvalidArgument, match=message):
        gymwire.RemoteEnv("127.0.0.1:1", token=token)


# -- TLS and mutual TLS -------------------------------------------------------------------------


def test_tls_client_with_the_right_ca_works(pki: Pki, monkeypatch: pytest.MonkeyPatch) -> None:
    with serving(**_tls(pki)) as port:
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca))
        _works(gymwire.RemoteEnv(f"grpcs://localhost:{port}", tls_ca=str(pki.ca)))
        vec = gymwire.RemoteVectorEnv(f"grpcs://127.0.0.1:{port}", 2, tls_ca=pki.ca)
        assert vec.reset(seed=0)[0].shape == (2, 4)
        vec.close()
        monkeypatch.setenv("GYMWIRE_TLS_CA", str(pki.ca))
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}"))


def test_plaintext_client_to_a_tls_server_fails_cleanly(pki: Pki) -> None:
    with serving(**_tls(pki)) as port:
        with pytest.raises(errors.Unavailable, match=f"connect to grpcs://127.0.0.1:{port}"):
            gymwire.RemoteEnv(f"grpc://127.0.0.1:{port}")


def test_tls_client_with_another_ca_fails_with_a_hint(pki: Pki) -> None:
    with serving(**_tls(pki)) as port:
        with pytest.raises(errors.Unavailable, match="the TLS handshake failed: check that tls_ca"):
            gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.untrusted_ca)


def test_tls_client_to_a_plaintext_server_fails_with_a_hint(pki: Pki) -> None:
    with serving() as port:
        with pytest.raises(errors.Unavailable, match=f"connect to grpc://127.0.0.1:{port}"):
            gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca)


def test_server_name_override_for_a_certificate_issued_to_another_name(
    pki: Pki, monkeypatch: pytest.MonkeyPatch
) -> None:
    with serving(**_tls(pki, cert="localhost_cert", key="localhost_key")) as port:
        with pytest.raises(errors.Unavailable, match="TLS handshake failed"):
            gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca)
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca, tls_server_name="localhost"))
        monkeypatch.setenv("GYMWIRE_TLS_SERVER_NAME", "localhost")
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca))


def test_mutual_tls_refuses_clients_without_a_trusted_certificate(pki: Pki) -> None:
    with serving(**_tls(pki, mutual=True)) as port:
        address = f"grpcs://127.0.0.1:{port}"
        # Either hint, depending on how far the handshake got; both say what to pass.
        hint = "TLS handshake.*tls_cert/tls_key"
        with pytest.raises(errors.Unavailable, match=hint):
            gymwire.RemoteEnv(address, tls_ca=pki.ca)
        with pytest.raises(errors.Unavailable, match=hint):
            gymwire.RemoteEnv(address, tls_ca=pki.ca, tls_cert=pki.untrusted_cert, tls_key=pki.untrusted_key)
        _works(gymwire.RemoteEnv(address, tls_ca=pki.ca, tls_cert=pki.client_cert, tls_key=pki.client_key))


def test_mutual_tls_with_a_token_and_everything_from_the_environment(
    pki: Pki, monkeypatch: pytest.MonkeyPatch
) -> None:
    with serving(**_tls(pki, mutual=True), token=TOKEN) as port:
        for var, value in [("GYMWIRE_TLS_CA", pki.ca), ("GYMWIRE_TLS_CERT", pki.client_cert),
                           ("GYMWIRE_TLS_KEY", pki.client_key)]:
            monkeypatch.setenv(var, str(value))
        with pytest.raises(errors.Unauthenticated, match="requires a bearer token"):
            gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}")
        monkeypatch.setenv("GYMWIRE_TOKEN", TOKEN)
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}"))


# -- client settings that are wrong -------------------------------------------------------------


def test_bad_client_settings_are_clear_errors(pki: Pki, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cases = [
        (dict(address="grpcs://127.0.0.1:1"), "pass tls_ca=PATH or set GYMWIRE_TLS_CA"),
        (dict(address="grpcs://127.0.0.1:1", tls_ca=pki.ca, tls_cert=pki.client_cert),
         "client certificate was given \\(tls_cert\\) without its key"),
        (dict(address="grpcs://127.0.0.1:1", tls_ca=pki.ca, tls_key=pki.client_key),
         "client key was given \\(tls_key\\) without its certificate"),
        (dict(address="grpc://127.0.0.1:1", tls_ca=pki.ca), "tls_ca given, but 'grpc://127.0.0.1:1' is a plaintext"),
        (dict(address="grpcs://127.0.0.1:1", tls_ca=tmp_path / "missing.pem"),
         f"cannot read CA certificate \\(tls_ca\\) {tmp_path / 'missing.pem'}"),
        (dict(address="grpcs://127.0.0.1:1", tls_ca=pki.client_key), "holds no PEM block of kind CERTIFICATE"),
        (dict(address="grpcs://127.0.0.1:1", tls_ca=pki.ca, tls_cert=pki.client_cert, tls_key=pki.untrusted_key),
         "are not a usable pair"),
        (dict(address="http://127.0.0.1:1"), "expected grpc://HOST:PORT \\(plaintext\\), grpcs://HOST:PORT"),
        (dict(address="grpcs://"), "has no HOST:PORT"),
    ]
    for kwargs, message in cases:
        with pytest.raises(errors.InvalidArgument, match=message):
            gymwire.RemoteEnv(**kwargs)  # type: ignore[arg-type]
    monkeypatch.setenv("GYMWIRE_TLS_CA", str(pki.ca))
    monkeypatch.setenv("GYMWIRE_TLS_CERT", str(pki.client_cert))
    with pytest.raises(errors.InvalidArgument, match="given \\(GYMWIRE_TLS_CERT\\) without its key"):
        gymwire.RemoteVectorEnv("grpcs://127.0.0.1:1", 2)
    monkeypatch.setenv("GYMWIRE_TOKEN_FILE", str(tmp_path / "no-token"))
    with pytest.raises(errors.InvalidArgument, match="cannot read token file \\(GYMWIRE_TOKEN_FILE\\)"):
        gymwire.RemoteEnv("127.0.0.1:1")


def test_environment_tls_settings_do_not_break_plaintext_addresses(monkeypatch: pytest.MonkeyPatch, pki: Pki) -> None:
    monkeypatch.setenv("GYMWIRE_TLS_CA", str(pki.ca))
    with serving() as port:
        _works(gymwire.RemoteEnv(f"127.0.0.1:{port}"))


# -- server settings that are wrong -------------------------------------------------------------


def test_bad_server_tls_options_are_clear_errors(pki: Pki) -> None:
    cert, key, ca = pki.read("server_cert"), pki.read("server_key"), pki.read("ca")
    cases = [
        (dict(tls_cert=cert), "tls_cert was given without tls_key"),
        (dict(tls_key=key), "tls_key was given without tls_cert"),
        (dict(tls_client_ca=ca), "tls_client_ca was given without tls_cert/tls_key"),
        (dict(tls_cert=key, tls_key=key), "tls_cert holds no PEM block of kind CERTIFICATE"),
        (dict(tls_cert=cert, tls_key=cert), "tls_key holds no PEM block of kind PRIVATE KEY"),
        (dict(tls_cert=cert, tls_key=key, tls_client_ca=b"-----BEGIN CERTIFICATE-----\ntruncated"),
         "tls_client_ca is not a valid PEM certificate"),
    ]
    for options, message in cases:
        with pytest.raises(errors.InvalidArgument, match=message):
            serve(ENV, "127.0.0.1:0", ServerOptions(**options))  # type: ignore[arg-type]
    # A key that is not the certificate's: grpc only says "Failed to bind"; the error says more.
    with pytest.raises(OSError, match="is the key the one the certificate was issued for"):
        serve(ENV, "127.0.0.1:0", ServerOptions(tls_cert=cert, tls_key=pki.read("client_key")))


# -- the non-loopback rule ----------------------------------------------------------------------


@pytest.mark.parametrize("listen", ["127.0.0.1:0", "127.3.2.1:5", "[::1]:0", "localhost:0", "LOCALHOST:1",
                                    "[::ffff:127.0.0.1]:1", "unix:/tmp/gymwire.sock"])
def test_loopback_and_local_sockets_need_no_tls(listen: str) -> None:
    auth.check_listen(listen, tls=False, insecure=False)


@pytest.mark.parametrize("listen", ["0.0.0.0:50051", "[::]:50051", ":50051", "192.168.1.2:1", "example.com:1"])
def test_non_loopback_without_tls_is_refused_unless_insecure(listen: str) -> None:
    with pytest.raises(errors.InvalidArgument, match=re.escape(f"listening on {listen} without TLS would let anyone")):
        auth.check_listen(listen, tls=False, insecure=False)
    auth.check_listen(listen, tls=True, insecure=False)
    auth.check_listen(listen, tls=False, insecure=True)


@pytest.mark.parametrize("listen", ["127.0.0.1", "::1:50051", "[::1]50051", "127.0.0.1:port"])
def test_malformed_listen_addresses_are_clear_errors(listen: str) -> None:
    with pytest.raises(errors.InvalidArgument, match="expected HOST:PORT"):
        auth.check_listen(listen, tls=False, insecure=False)


def test_serve_refuses_all_interfaces_without_tls_and_serves_with_insecure_or_tls(pki: Pki) -> None:
    with pytest.raises(errors.InvalidArgument,
                       match="listening on 0.0.0.0:0 without TLS would let anyone on the network drive this env; "
                             "pass --tls-cert/--tls-key .*, or --insecure to accept that"):
        serve(ENV, "0.0.0.0:0", ServerOptions())
    with serving("0.0.0.0:0", insecure=True) as port:
        _works(gymwire.RemoteEnv(f"127.0.0.1:{port}"))
    with serving("0.0.0.0:0", **_tls(pki)) as port:
        _works(gymwire.RemoteEnv(f"grpcs://127.0.0.1:{port}", tls_ca=pki.ca))


# -- gymwire-serve ------------------------------------------------------------------------------


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(SERVE), ENV, *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "MUJOCO_GL": "egl"})


def test_cli_refuses_all_interfaces_without_tls() -> None:
    r = _run("--listen", "0.0.0.0:0")
    assert r.returncode == 2, r.stderr
    assert "listening on 0.0.0.0:0 without TLS would let anyone on the network drive this env" in r.stderr
    assert "--insecure to accept that" in r.stderr and "Traceback" not in r.stderr


def test_cli_bad_security_flags_are_clear_errors(pki: Pki, tmp_path: Path) -> None:
    empty = tmp_path / "empty-token"
    empty.write_text(" \n")
    cases = [
        (["--tls-cert", str(pki.server_cert)], "--tls-cert needs --tls-key"),
        (["--tls-key", str(pki.server_key)], "--tls-key needs --tls-cert"),
        (["--tls-client-ca", str(pki.ca)], "--tls-client-ca needs --tls-cert and --tls-key"),
        (["--tls-cert", str(tmp_path / "nope.pem"), "--tls-key", str(pki.server_key)],
         f"cannot read TLS certificate {tmp_path / 'nope.pem'}"),
        (["--tls-cert", str(pki.server_key), "--tls-key", str(pki.server_key)],
         f"TLS certificate {pki.server_key} holds no PEM block of kind CERTIFICATE"),
        (["--tls-cert", str(pki.server_cert), "--tls-key", str(pki.client_key)], "are not a usable pair"),
        (["--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key), "--tls-client-ca",
          str(pki.server_key)], f"client CA {pki.server_key} holds no PEM block"),
        (["--token-file", str(empty)], f"token file {empty}: the token is empty"),
        (["--token-file", str(tmp_path / "missing")], f"cannot read token file {tmp_path / 'missing'}"),
    ]
    for args, message in cases:
        r = _run(*args, "--listen", "127.0.0.1:0")
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr, r.stderr


def test_cli_serves_mutual_tls_with_a_token(pki: Pki, tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    proc = subprocess.Popen(
        [str(SERVE), ENV, "--listen", "127.0.0.1:0", "--tls-cert", str(pki.server_cert), "--tls-key",
         str(pki.server_key), "--tls-client-ca", str(pki.ca), "--token-file", str(token_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith(f"gymwire-serve: serving {ENV} on grpcs://127.0.0.1:"), line
        address = line.strip().rsplit(" ", 1)[-1]
        client = dict(tls_ca=pki.ca, tls_cert=pki.client_cert, tls_key=pki.client_key)
        with pytest.raises(errors.Unauthenticated):
            gymwire.RemoteEnv(address, **client)
        _works(gymwire.RemoteEnv(address, **client, token=TOKEN))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
