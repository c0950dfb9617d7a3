"""The zenoh worker over the wire: a Python zenoh client speaks to it as the Rust ``ZenohClient``
does (protobuf payloads, ``gymwire.v1.Status`` in error replies), and it answers as the gRPC
server does, since both call the one Rust service (:mod:`gymwire.service`).

Every zenoh query and liveliness query carries a timeout, and every subprocess wait is bounded,
so no test can hang."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import gymnasium as gym
import numpy as np
import pytest
import zenoh

from conftest import running
from gymwire import codec
from gymwire.errors import InvalidArgument
from gymwire.service import ServerOptions
from gymwire.v1 import env_pb2, rollout_pb2, service_pb2, service_pb2_grpc
from gymwire.zenoh_worker import (
    ZenohOptions,
    ZenohWorker,
    default_worker_id,
    env_chunk,
    env_from_chunk,
    import_zenoh,
    serve_zenoh,
    worker_key,
)

TIMEOUT = 10.0  # seconds, for every zenoh query


def _free_port() -> int:
    # zenoh cannot report the port it bound for tcp/...:0, so a free one is picked first.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def _live(session: zenoh.Session, keyexpr: str = "gymwire/**") -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(keyexpr, timeout=2.0) if r.ok is not None)


def _wait_live(session: zenoh.Session, want: list[str], keyexpr: str = "gymwire/**") -> list[str]:
    deadline = time.monotonic() + TIMEOUT
    while (got := _live(session, keyexpr)) != want and time.monotonic() < deadline:
        time.sleep(0.1)
    return got


class Remote:
    """A client of one worker key, as Rust's ``ZenohClient`` queries it."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.session, self.key = session, key

    def raw(self, op: str, payload: bytes, key: str | None = None) -> tuple[bytes | None, service_pb2.Status | None]:
        """The reply's payload, or the decoded Status of an error reply."""
        replies = list(self.session.get(f"{key or self.key}/{op}", payload=payload, timeout=TIMEOUT))
        assert len(replies) == 1, f"expected one reply to {op}, got {len(replies)} (no worker, or a timeout)"
        r = replies[0]
        if r.ok is not None:
            return r.ok.payload.to_bytes(), None
        raw = r.err.payload.to_bytes()
        # zenoh's own error replies (a query timing out) are zenoh/string text, not a Status.
        assert r.err.encoding == zenoh.Encoding.APPLICATION_PROTOBUF, f"{op}: error reply {r.err.encoding}: {raw!r}"
        status = service_pb2.Status()
        status.ParseFromString(raw)
        return None, status

    def ok(self, op: str, req: object, reply: type, key: str | None = None) -> object:
        out, status = self.raw(op, req.SerializeToString(), key)  # type: ignore[attr-defined]
        assert status is None, f"{op} failed: {status}"
        msg = reply()
        msg.ParseFromString(out)
        return msg

    def err(self, op: str, req: object, key: str | None = None) -> service_pb2.Status:
        out, status = self.raw(op, req.SerializeToString(), key)  # type: ignore[attr-defined]
        assert status is not None, f"{op} succeeded where it must fail"
        return status

    def call(self, sid: str, **kind: object) -> service_pb2.SessionResponse:
        req = service_pb2.CallRequest(session_id=sid, request=service_pb2.SessionRequest(id=7, **kind))
        return self.ok("call", req, service_pb2.SessionResponse)  # type: ignore[return-value]


@pytest.fixture
def pendulum() -> Iterator[tuple[ZenohWorker, Remote]]:
    """A worker serving Pendulum-v1 in this process, and a client session joined to it."""
    port = _free_port()
    worker = serve_zenoh("Pendulum-v1", "test", "w1", ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    session = _client(port)
    try:
        assert _wait_live(session, worker.keys) == worker.keys
        yield worker, Remote(session, worker.keys[0])
    finally:
        worker.stop()
        session.close()


def test_keys_are_checked_and_env_ids_round_trip() -> None:
    assert worker_key("lab", "gymwire/Robot-v0", "w1") == "gymwire/lab/gymwire~Robot-v0/w1"
    assert env_from_chunk(env_chunk("gymwire/Robot-v0")) == "gymwire/Robot-v0"
    for ns, env, w in [("", "E", "w"), ("a/b", "E", "w"), ("n", "E*", "w"), ("n", "E", "w#"), ("n", "E$", "w"),
                       ("n", "E", "w?"), ("n", "E", "a/b"), ("n", "", "w")]:
        with pytest.raises(InvalidArgument, match="cannot be a zenoh key chunk"):
            worker_key(ns, env, w)
    with pytest.raises(InvalidArgument, match="peer, client or router"):
        ZenohOptions(mode="server").to_config()
    with pytest.raises(InvalidArgument, match="PROTOCOL/ADDRESS"):
        ZenohOptions(listen=["127.0.0.1:7447"]).to_config()


def test_endpoints_without_a_config_file_turn_multicast_scouting_off(tmp_path: Path) -> None:
    off = ZenohOptions(connect=["tcp/127.0.0.1:7447"], mode="client").to_config()
    assert off.get_json("scouting/multicast/enabled") == "false"
    assert off.get_json("mode") == '"client"'
    assert "tcp/127.0.0.1:7447" in off.get_json("connect/endpoints")
    # A config file says what the network is; the flags do not override its scouting.
    f = tmp_path / "zenoh.json5"
    f.write_text('{ scouting: { multicast: { enabled: true } } }')
    assert ZenohOptions(config_file=str(f), connect=["tcp/127.0.0.1:7447"]).to_config().get_json(
        "scouting/multicast/enabled") == "true"
    with pytest.raises(InvalidArgument, match="zenoh config"):
        ZenohOptions(config_file=str(tmp_path / "missing.json5")).to_config()


def test_options_from_the_environment_read_as_rust_reads_them(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GYMWIRE_ZENOH_CONNECT", " tcp/10.0.0.1:7447, ,tcp/10.0.0.2:7447 ")
    monkeypatch.setenv("GYMWIRE_ZENOH_MODE", "client")
    monkeypatch.setenv("GYMWIRE_ZENOH_CONFIG", " ")
    assert ZenohOptions.from_env() == ZenohOptions(connect=["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"], mode="client")


def test_default_worker_id_is_host_and_pid() -> None:
    wid = default_worker_id()
    assert wid.endswith(f"-{os.getpid()}") and len(wid) > len(f"-{os.getpid()}")
    assert not any(c in wid for c in "/*$?#")


def test_handshake_fills_the_env_id_from_the_key(pendulum: tuple[ZenohWorker, Remote]) -> None:
    _, remote = pendulum
    hs = remote.ok("handshake", env_pb2.HandshakeRequest(), env_pb2.HandshakeResponse)
    assert hs.spec.id == "Pendulum-v1" and hs.protocol_version == 1 and "rollout" in hs.capabilities
    assert list(hs.env_ids) == ["Pendulum-v1"] and hs.server.startswith("gymwire-rust/")
    # An empty request's env id comes from the key: another env's key is an unknown env.
    st = remote.err("handshake", env_pb2.HandshakeRequest(), key="gymwire/test/CartPole-v1/w1")
    assert st.code == grpc.StatusCode.NOT_FOUND.value[0] and "CartPole-v1" in st.message
    st = remote.err("handshake", env_pb2.HandshakeRequest(protocol_version=99))
    assert st.code == grpc.StatusCode.FAILED_PRECONDITION.value[0]


def test_open_reset_step_close_equal_the_local_env(pendulum: tuple[ZenohWorker, Remote]) -> None:
    _, remote = pendulum
    opened = remote.ok("open", env_pb2.OpenRequest(), env_pb2.OpenResponse)
    sid = opened.session_id
    assert sid and opened.handshake.spec.id == "Pendulum-v1"
    local = gym.make("Pendulum-v1")
    obs_local, _ = local.reset(seed=3)
    r = remote.call(sid, reset=env_pb2.ResetRequest(seed=3))
    assert r.id == 7 and r.WhichOneof("kind") == "reset"
    np.testing.assert_array_equal(codec.value_from_pb(r.reset.observation), obs_local)
    for a in (0.5, -1.0, 2.0):
        action = np.array([a], np.float32)
        obs_local, reward, terminated, truncated, _ = local.step(action)
        s = remote.call(sid, step=env_pb2.StepRequest(action=codec.value_to_pb(action))).step
        np.testing.assert_array_equal(codec.value_from_pb(s.observation), obs_local)
        assert (s.reward, s.terminated, s.truncated) == (reward, terminated, truncated)
    remote.ok("close", service_pb2.CloseSessionRequest(session_id=sid), service_pb2.CloseSessionResponse)
    st = remote.err("call", service_pb2.CallRequest(session_id=sid, request=service_pb2.SessionRequest(
        step=env_pb2.StepRequest(action=codec.value_to_pb(np.zeros(1, np.float32))))))
    assert st.code == grpc.StatusCode.NOT_FOUND.value[0] and "is not open" in st.message


def test_a_rollout_equals_hand_stepping(pendulum: tuple[ZenohWorker, Remote]) -> None:
    _, remote = pendulum
    sid = remote.ok("open", env_pb2.OpenRequest(), env_pb2.OpenResponse).session_id
    T, dx, du = 20, 3, 1
    k = np.linspace(-1.5, 1.5, T).reshape(T, du)
    f = lambda a: codec.tensor_to_pb(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    ctrl = rollout_pb2.LinearGaussianController(gain=f(np.zeros((T, du, dx))), bias=f(k), chol=f(np.zeros((T, du, du))))
    req = rollout_pb2.RolloutRequest(controller=ctrl, rollouts=[rollout_pb2.RolloutSpec(reset_seed=5)], horizon=T)
    traj = remote.call(sid, rollout=req).rollout.trajectories[0]
    local = gym.make("Pendulum-v1")
    obs, _ = local.reset(seed=5)
    states, rewards = [obs], []
    for t in range(T):
        obs, reward, *_ = local.step(k[t].astype(np.float32))
        states.append(obs)
        rewards.append(reward)
    assert traj.length == T
    np.testing.assert_allclose(codec.tensor_from_pb(traj.states), np.array(states, np.float64), rtol=1e-6)
    np.testing.assert_allclose(np.array(traj.rewards), rewards, rtol=1e-6)


def test_errors_are_the_grpc_servers_statuses(pendulum: tuple[ZenohWorker, Remote]) -> None:
    _, remote = pendulum
    sid = remote.ok("open", env_pb2.OpenRequest(), env_pb2.OpenResponse).session_id
    step = service_pb2.SessionRequest(step=env_pb2.StepRequest(action=codec.value_to_pb(np.zeros(1, np.float32))))
    cases = [
        ("call", "Call", service_pb2.CallRequest(session_id="nope", request=step)),
        ("close", "CloseSession", service_pb2.CloseSessionRequest(session_id="nope")),
        ("call", "Call", service_pb2.CallRequest(session_id=sid, request=service_pb2.SessionRequest(
            open=env_pb2.OpenRequest()))),
        ("open", "OpenSession", env_pb2.OpenRequest(env_id="Pendulum-v1", num_envs=10_000)),
        ("handshake", "Handshake", env_pb2.HandshakeRequest(env_id="NoSuchEnv-v0")),
    ]
    with running("Pendulum-v1") as address, grpc.insecure_channel(address.removeprefix("grpc://")) as channel:
        stub = service_pb2_grpc.EnvServiceStub(channel)
        # Both servers number their sessions alike, so the open session has the same id on both.
        assert stub.OpenSession(env_pb2.OpenRequest(), timeout=TIMEOUT).session_id == sid
        for op, rpc, req in cases:
            with pytest.raises(grpc.RpcError) as e:
                getattr(stub, rpc)(req, timeout=TIMEOUT)
            st = remote.err(op, req)
            assert (st.code, st.message) == (e.value.code().value[0], e.value.details()), rpc
    # An env-level error (step before reset) is an error reply too, as Call's abort is over gRPC.
    st = remote.err("call", service_pb2.CallRequest(session_id=sid, request=step))
    assert st.code == grpc.StatusCode.FAILED_PRECONDITION.value[0] and st.message.startswith("reset needed")


def test_unknown_ops_and_undecodable_payloads_are_refused(pendulum: tuple[ZenohWorker, Remote]) -> None:
    _, remote = pendulum
    _, st = remote.raw("teleport", b"")
    assert st is not None and st.code == grpc.StatusCode.UNIMPLEMENTED.value[0] and "handshake, open" in st.message
    _, st = remote.raw("call", b"\xff\xff\xff")
    assert st is not None and st.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and "CallRequest" in st.message
    # The worker still serves.
    assert remote.ok("handshake", env_pb2.HandshakeRequest(), env_pb2.HandshakeResponse).spec.id == "Pendulum-v1"


def test_oversized_requests_are_resource_exhausted() -> None:
    port = _free_port()
    opts = ServerOptions(max_message_bytes=1000)
    with serve_zenoh("Pendulum-v1", "big", "w1", ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), opts) as worker:
        session = _client(port)
        try:
            assert _wait_live(session, worker.keys) == worker.keys
            req = env_pb2.OpenRequest(render_mode="x" * 2000)
            st = Remote(session, worker.keys[0]).err("open", req)
            assert st.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0] and "at most 1000" in st.message
        finally:
            session.close()


def test_queries_are_answered_concurrently() -> None:
    # Two steps of 1 s each on two sessions: a worker answering in its callback thread would take 2 s.
    port = _free_port()
    opts = ServerOptions(env_kwargs={"delay": 1.0})
    with serve_zenoh("slow_env:SlowEnv", "slow", "w1", ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]), opts) as w:
        session = _client(port)
        try:
            assert _wait_live(session, w.keys) == w.keys
            remote = Remote(session, w.keys[0])
            sids = [remote.ok("open", env_pb2.OpenRequest(), env_pb2.OpenResponse).session_id for _ in range(2)]
            for sid in sids:
                remote.call(sid, reset=env_pb2.ResetRequest())
            results: queue.Queue[object] = queue.Queue()

            def step(sid: str) -> None:
                try:
                    results.put(remote.call(sid, step=env_pb2.StepRequest(
                        action=codec.value_to_pb(np.zeros(1, np.float32)))).step)
                except BaseException as e:  # noqa: BLE001 - reported by the main thread
                    results.put(e)

            start = time.monotonic()
            threads = [threading.Thread(target=step, args=(sid,)) for sid in sids]
            for t in threads:
                t.start()
            for t in threads:
                t.join(TIMEOUT)
            elapsed = time.monotonic() - start
            got = [results.get(timeout=1) for _ in sids]
            assert all(isinstance(g, env_pb2.StepResponse) for g in got), got
            assert elapsed < 1.8, f"two 1 s steps took {elapsed:.2f} s: queries were answered one at a time"
        finally:
            session.close()


def test_the_token_is_visible_until_stop() -> None:
    port = _free_port()
    worker = serve_zenoh("Pendulum-v1", zenoh_options=ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    session = _client(port)
    try:
        # The defaults: namespace "default", worker id host-pid.
        key = f"gymwire/default/Pendulum-v1/{default_worker_id()}"
        assert worker.keys == [key]
        assert _wait_live(session, [key]) == [key]
        assert _live(session, "gymwire/other/**") == []
        worker.stop()
        assert _wait_live(session, []) == []
        worker.stop()  # idempotent
    finally:
        worker.stop()
        session.close()


def test_a_taken_listen_endpoint_is_an_os_error() -> None:
    endpoint = ZenohOptions(listen=[f"tcp/127.0.0.1:{_free_port()}"])
    with serve_zenoh("Pendulum-v1", "test", "w1", endpoint), pytest.raises(OSError, match="cannot open a zenoh"):
        serve_zenoh("Pendulum-v1", "test", "w2", endpoint)


def test_a_missing_zenoh_is_a_clear_error_and_grpc_does_not_need_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "zenoh", None)
    with pytest.raises(ImportError, match=r"gymwire\[zenoh\]"):
        import_zenoh()
    code = "import sys; import gymwire.server, gymwire.zenoh_worker; assert 'zenoh' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# -- gymwire-serve --transport zenoh ------------------------------------------------------------


def _gymwire_serve(*args: str) -> subprocess.Popen[str]:
    exe = Path(sys.executable).with_name("gymwire-serve")
    return subprocess.Popen([str(exe), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "MUJOCO_GL": "egl"})


def _first_line(proc: subprocess.Popen[str], timeout: float = 60.0) -> str:
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True).start()  # type: ignore[union-attr]
    try:
        line = lines.get(timeout=timeout)
    except queue.Empty:
        proc.kill()
        raise AssertionError(f"gymwire-serve printed nothing within {timeout} s") from None
    if not line:
        proc.kill()
        raise AssertionError(f"gymwire-serve printed nothing; stderr: {proc.communicate(timeout=10)[1]}")
    return line.strip()


def test_gymwire_serve_transport_zenoh_serves_prints_its_key_and_stops_on_sigterm() -> None:
    port = _free_port()
    proc = _gymwire_serve("Pendulum-v1", "--transport", "zenoh", "--namespace", "cli", "--worker-id", "w9",
                          "--listen", f"tcp/127.0.0.1:{port}")
    session = _client(port)
    try:
        key = "gymwire/cli/Pendulum-v1/w9"
        assert _first_line(proc) == f"gymwire: serving on zenoh:{key}"
        assert _wait_live(session, [key]) == [key]
        hs = Remote(session, key).ok("handshake", env_pb2.HandshakeRequest(), env_pb2.HandshakeResponse)
        assert hs.spec.id == "Pendulum-v1"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        assert "stopped" in proc.stderr.read()  # type: ignore[union-attr]
        assert _wait_live(session, []) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        session.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--token-file", "token"], "--token-file with --transport zenoh: --tls-*/--token-file secure the gRPC port"),
        (["--tls-cert", "c.pem", "--tls-key", "k.pem"], "--tls-cert, --tls-key with --transport zenoh"),
        (["--insecure"], "--insecure with --transport zenoh"),
        (["--namespace", "a/b"], "namespace 'a/b' cannot be a zenoh key chunk"),
        (["--worker-id", "w*"], "worker id 'w*' cannot be a zenoh key chunk"),
        (["--listen", "127.0.0.1:7447"], "expected PROTOCOL/ADDRESS"),
    ],
)
def test_gymwire_serve_transport_zenoh_refuses(args: list[str], message: str) -> None:
    proc = _gymwire_serve("Pendulum-v1", "--transport", "zenoh", *args)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert message in err and "serving" not in out


def test_zenoh_flags_need_transport_zenoh() -> None:
    proc = _gymwire_serve("Pendulum-v1", "--namespace", "lab", "--connect", "tcp/127.0.0.1:7447")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--namespace, --connect only apply with --transport zenoh" in err
