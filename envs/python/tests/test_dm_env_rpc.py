"""dm_env_rpc, as the Rust server speaks it: DeepMind's compliance suite (shipped in the
``dm-env-rpc`` wheel) against a native env served by ``gymwire serve`` and against a MuJoCo env
served by this package's Python server behind ``gymwire bridge --listen``; ``DmEnvAdaptor``
episodes compared step for step with Gymnasium; the rollout extension; and the vendored
``dm_env_rpc.proto`` checked against the wheel's descriptor.

The Rust binary comes from ``$GYMWIRE_BIN``, else ``target/debug/gymwire`` (built with cargo
when missing; ``scripts/test.sh`` builds it first).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import grpc
import gymnasium
import numpy as np
import pytest
from dm_env import StepType
from dm_env_rpc.v1 import compliance, dm_env_adaptor, dm_env_rpc_pb2, tensor_utils
from dm_env_rpc.v1 import connection as dm_connection
from dm_env_rpc.v1 import error as dm_error
from google.protobuf import any_pb2, descriptor_pb2

from conftest import running
from gymwire.v1 import rollout_pb2, tensor_pb2

REPO = Path(__file__).resolve().parents[3]
# A Gymnasium MuJoCo env: float32 actions in [-1, 1]^2, float64 observations, a 50-step limit.
MUJOCO_ENV = "Reacher-v5"


def gymwire_bin() -> Path:
    explicit = os.environ.get("GYMWIRE_BIN")
    if explicit:
        return Path(explicit)
    path = REPO / "target" / "debug" / "gymwire"
    if not path.exists():
        subprocess.run(["cargo", "build", "--locked", "--bin", "gymwire"], cwd=REPO, check=True)
    return path


@pytest.fixture(scope="module")
def _processes() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            pytest.fail(f"{p.args} did not stop within 20 s of SIGTERM")


def start(procs: list[subprocess.Popen[str]], *args: str) -> str:
    """Starts ``gymwire ARGS`` and returns the ``HOST:PORT`` it prints."""
    p = subprocess.Popen([str(gymwire_bin()), *args], stdout=subprocess.PIPE, text=True)
    procs.append(p)
    assert p.stdout is not None
    line = p.stdout.readline()
    m = re.search(r"on grpc://(\S+)", line)
    assert m, f"gymwire {' '.join(args)} printed {line!r}, expected '... on grpc://HOST:PORT'"
    return m.group(1)


@pytest.fixture(scope="module")
def servers(_processes: list[subprocess.Popen[str]]) -> Iterator[dict[str, str]]:
    """``native``: ``gymwire serve PointMass-v0``; ``mujoco``: a Python server for Reacher-v5
    with the Rust relay in front."""
    native = start(_processes, "serve", "PointMass-v0", "--listen", "127.0.0.1:0")
    with running(MUJOCO_ENV) as python_address:
        relay = start(_processes, "bridge", "--from", python_address, "--listen", "127.0.0.1:0")
        yield {"native": native, "mujoco": relay}


class _Connected:
    """A dm_env_rpc connection to ``self.address`` for each test (set by the ``_address``
    fixture from the class's ``server``)."""

    address: str
    server: str
    # Collected only as the per-server subclasses below (pytest collects every TestCase).
    __test__ = False

    def setUp(self) -> None:
        self._channel = grpc.insecure_channel(self.address)
        self._connection = dm_connection.Connection(self._channel)
        self._worlds: list[str] = []
        super().setUp()  # type: ignore[misc]

    def tearDown(self) -> None:
        super().tearDown()  # type: ignore[misc]
        # The suite's own tearDown (leaving the world) runs first; then our worlds go.
        self._connection.send(dm_env_rpc_pb2.LeaveWorldRequest())
        for w in self._worlds:
            self._connection.send(dm_env_rpc_pb2.DestroyWorldRequest(world_name=w))
        self._connection.close()
        self._channel.close()

    def new_world(self) -> str:
        name = self._connection.send(dm_env_rpc_pb2.CreateWorldRequest()).world_name
        self._worlds.append(name)
        return name

    @property
    def connection(self) -> dm_connection.Connection:
        return self._connection


class _CreateDestroyWorld(_Connected, compliance.CreateDestroyWorld):
    required_world_settings: dict[str, object] = {}
    invalid_world_settings = {
        "env_id": tensor_utils.pack_tensor("NoSuchEnv-v0"),
        "seed": tensor_utils.pack_tensor(-1),
        "no_such_setting": tensor_utils.pack_tensor(1),
    }
    has_multiple_world_support = True


class _WithWorld(_Connected):
    """A created world (not joined) for each test."""

    def setUp(self) -> None:
        super().setUp()
        self._world = self.new_world()

    @property
    def world_name(self) -> str:
        return self._world


class _JoinLeaveWorld(_WithWorld, compliance.JoinLeaveWorld):
    invalid_join_settings = {"no_such_setting": tensor_utils.pack_tensor(1)}


class _Reset(_WithWorld, compliance.Reset):
    def join_world(self) -> dm_env_rpc_pb2.ActionObservationSpecs:
        return self._connection.send(dm_env_rpc_pb2.JoinWorldRequest(world_name=self._world)).specs


class _ResetWorld(_WithWorld, compliance.ResetWorld):
    pass


class _Step(_Connected, compliance.Step):
    def setUp(self) -> None:
        super().setUp()
        world = self.new_world()
        self._specs = self._connection.send(dm_env_rpc_pb2.JoinWorldRequest(world_name=world)).specs

    @property
    def specs(self) -> dm_env_rpc_pb2.ActionObservationSpecs:
        return self._specs


@pytest.fixture(scope="class")
def _address(request: pytest.FixtureRequest, servers: dict[str, str]) -> None:
    request.cls.address = servers[request.cls.server]


# Every compliance class against both servers: pytest collects these unittest classes.
for _server in ("native", "mujoco"):
    for _base in (_CreateDestroyWorld, _JoinLeaveWorld, _Reset, _ResetWorld, _Step):
        _name = f"Test{_base.__name__.lstrip('_')}_{_server}"
        # No module-level name but this one: pytest collects any class marked __test__.
        globals()[_name] = pytest.mark.usefixtures("_address")(
            type(_name, (_base,), {"server": _server, "__test__": True}))


def open_world(address: str,
               **settings: object) -> tuple[dm_connection.Connection, dm_env_rpc_pb2.ActionObservationSpecs]:
    conn = dm_connection.create_secure_channel_and_connect(address, grpc.local_channel_credentials())
    packed = {k: tensor_utils.pack_tensor(v) for k, v in settings.items()}
    world = conn.send(dm_env_rpc_pb2.CreateWorldRequest(settings=packed)).world_name
    specs = conn.send(dm_env_rpc_pb2.JoinWorldRequest(world_name=world)).specs
    return conn, specs


def test_dm_env_adaptor_matches_gymnasium_step_for_step(servers: dict[str, str]) -> None:
    """The world's episode is Gymnasium's: same reset for the seed, same observations and
    rewards for the same actions, and the time limit ends it as a truncation (discount 1)."""
    conn, specs = open_world(servers["mujoco"], env_id=MUJOCO_ENV, seed=7)
    env = dm_env_adaptor.DmEnvAdaptor(conn, specs)
    reference = gymnasium.make(MUJOCO_ENV)
    obs0, _ = reference.reset(seed=7)
    first = env.reset()
    assert first.step_type == StepType.FIRST and first.reward is None
    np.testing.assert_array_equal(first.observation["observation"], obs0)
    rng = np.random.default_rng(0)
    for t in range(1, 51):
        a = rng.uniform(-1, 1, size=2).astype(np.float32)
        ts = env.step({"action": a})
        obs, reward, terminated, truncated, _ = reference.step(a)
        np.testing.assert_array_equal(ts.observation["observation"], obs)
        assert ts.reward == reward
        if t < 50:
            assert ts.step_type == StepType.MID and not (terminated or truncated)
        else:
            assert truncated and not terminated
            assert ts.step_type == StepType.LAST and ts.discount == 1.0
    # The next step starts a new sequence whatever its actions.
    assert env.step({"action": np.zeros(2, np.float32)}).step_type == StepType.FIRST
    conn.close()


def test_out_of_bounds_and_wrong_type_actions_are_refused_without_stepping(servers: dict[str, str]) -> None:
    conn, specs = open_world(servers["native"], seed=1)
    (uid,) = specs.actions
    obs_uids = list(specs.observations)
    start = conn.send(dm_env_rpc_pb2.StepRequest(requested_observations=obs_uids))
    before = {u: tensor_utils.unpack_tensor(t) for u, t in start.observations.items()}
    spec = specs.actions[uid]
    too_big = np.full(spec.shape, 1e9, tensor_utils.data_type_to_np_type(spec.dtype))
    with pytest.raises(dm_error.DmEnvRpcError, match="invalid action"):
        conn.send(dm_env_rpc_pb2.StepRequest(actions={uid: tensor_utils.pack_tensor(too_big)}))
    wrong = np.zeros(spec.shape, np.float64 if spec.dtype == dm_env_rpc_pb2.FLOAT else np.float32)
    with pytest.raises(dm_error.DmEnvRpcError, match="payload, expected"):
        conn.send(dm_env_rpc_pb2.StepRequest(actions={uid: tensor_utils.pack_tensor(wrong)}))
    # Nothing moved: a zero action from the same state gives what a fresh world gives.
    zero = np.zeros(spec.shape, tensor_utils.data_type_to_np_type(spec.dtype))
    after = conn.send(
        dm_env_rpc_pb2.StepRequest(actions={uid: tensor_utils.pack_tensor(zero)}, requested_observations=obs_uids)
    )
    conn2, _ = open_world(servers["native"], seed=1)
    conn2.send(dm_env_rpc_pb2.StepRequest())
    fresh = conn2.send(
        dm_env_rpc_pb2.StepRequest(actions={uid: tensor_utils.pack_tensor(zero)}, requested_observations=obs_uids)
    )
    for u in obs_uids:
        np.testing.assert_array_equal(tensor_utils.unpack_tensor(after.observations[u]),
                                      tensor_utils.unpack_tensor(fresh.observations[u]))
    assert before  # the start returned observations
    conn.close()
    conn2.close()


def test_rollout_extension_runs_a_server_side_rollout(servers: dict[str, str]) -> None:
    conn, specs = open_world(servers["native"], seed=3)
    (act,) = specs.actions.values()
    du = int(np.prod(act.shape))
    obs = [s for s in specs.observations.values() if s.name == "observation"][0]
    dx = int(np.prod(obs.shape))
    horizon = 5

    def f64(a: np.ndarray) -> tensor_pb2.Tensor:
        a = np.ascontiguousarray(a, np.float64)
        return tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT64, shape=list(a.shape), data=a.tobytes())

    controller = rollout_pb2.LinearGaussianController(
        gain=f64(np.zeros((horizon, du, dx))),
        bias=f64(np.zeros((horizon, du))),
        chol=f64(np.zeros((horizon, du, du))),
    )
    req = rollout_pb2.RolloutRequest(
        controller=controller, rollouts=[rollout_pb2.RolloutSpec(reset_seed=3, noise_seed=0)], horizon=horizon
    )
    packed = any_pb2.Any()
    packed.Pack(req)
    reply = conn.send(packed)
    resp = rollout_pb2.RolloutResponse()
    assert reply.Unpack(resp), reply.type_url
    assert [t.length for t in resp.trajectories] == [horizon]
    unknown = any_pb2.Any(type_url="type.googleapis.com/no.such.Extension")
    with pytest.raises(dm_error.DmEnvRpcError, match="not supported"):
        conn.send(unknown)
    conn.close()


def test_the_vendored_proto_is_the_wheels() -> None:
    """proto/dm_env_rpc/v1/dm_env_rpc.proto compiles to the descriptor the wheel was built from
    (json names aside, which protoc derives)."""
    import grpc_tools
    from dm_env_rpc.v1 import dm_env_rpc_pb2 as wheel_pb2
    from grpc_tools import protoc

    wheel = descriptor_pb2.FileDescriptorProto()
    wheel_pb2.DESCRIPTOR.CopyToProto(wheel)
    include = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "set.bin"
        rc = protoc.main(["protoc", f"-I{include}", f"-I{REPO / 'proto'}", f"--descriptor_set_out={out}",
                          "dm_env_rpc/v1/dm_env_rpc.proto"])
        assert rc == 0
        fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    ours = fds.file[0]

    def strip(m: descriptor_pb2.DescriptorProto) -> None:
        for f in m.field:
            f.ClearField("json_name")
        for n in m.nested_type:
            strip(n)

    for m in ours.message_type:
        strip(m)
    assert ours == wheel


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_remote_env_over_the_framed_path_equals_grpc(_processes: list[subprocess.Popen[str]]) -> None:
    """RemoteEnv reaches a Rust server's framed fast path (tcp:// and unix:) through the same
    Rust client, with the same episodes as over gRPC."""
    import gymwire

    sock = Path(tempfile.mkdtemp()) / "env.sock"
    p = subprocess.Popen([str(gymwire_bin()), "serve", "Nav2D-v0", "--listen", "127.0.0.1:0",
                          "--framed", "tcp://127.0.0.1:0", "--framed", f"unix:{sock}"],
                         stdout=subprocess.PIPE, text=True)
    _processes.append(p)
    assert p.stdout is not None
    addresses = [p.stdout.readline().split(" on ")[-1].strip() for _ in range(3)]
    assert [a.split(":")[0] for a in addresses] == ["grpc", "tcp", "unix"], addresses
    runs = []
    for address in addresses:
        env = gymwire.RemoteEnv(address)
        obs, _ = env.reset(seed=4)
        steps = [env.step(np.array([0.3, -0.2]))[:4] for _ in range(5)]
        runs.append((obs, steps))
        env.close()
    for obs, steps in runs[1:]:
        np.testing.assert_array_equal(obs, runs[0][0])
        for (o, r, te, tr), (o0, r0, te0, tr0) in zip(steps, runs[0][1], strict=True):
            np.testing.assert_array_equal(o, o0)
            assert (r, te, tr) == (r0, te0, tr0)
