"""gymwire: Gymnasium envs over the network, for guided cost learning across processes.

- :class:`RemoteEnv` / :class:`RemoteVectorEnv`: clients that are a ``gymnasium.Env`` and a
  ``gymnasium.vector.VectorEnv``.
- :func:`gymwire.server.serve` and the ``gymwire-serve`` command: serve any Gymnasium env over
  gRPC and the framed path, or (``--transport zenoh``, :func:`gymwire.zenoh_worker.serve_zenoh`)
  as a zenoh worker; every transport answers through the Rust core's service
  (:mod:`gymwire.service`) around the env adapter (:mod:`gymwire.adapter`).
- ``gymwire/Reacher3Link-v0`` and ``gymwire/PegInsertion-v0``: the paper's MuJoCo tasks,
  registered on import.
"""

from __future__ import annotations

import gymnasium as _gym

__version__ = "0.1.0"

from gymwire.client import RemoteEnv, RemoteVectorEnv  # noqa: E402
from gymwire.envs import register_envs  # noqa: E402

register_envs()
if "gymwire/Remote-v0" not in _gym.registry:
    # So gymnasium.make("gymwire/Remote-v0", address=...) works and RemoteEnv.spec.make() too.
    # So gymnasium.make_vec("gymwire/Remote-v0", n, vectorization_mode="vector_entry_point", address=...)
    # makes a RemoteVectorEnv (one session of n instances).
    _gym.register(id="gymwire/Remote-v0", entry_point="gymwire.client:RemoteEnv",
                  vector_entry_point="gymwire.client:RemoteVectorEnv", disable_env_checker=True)

__all__ = ["RemoteEnv", "RemoteVectorEnv", "__version__", "register_envs"]
