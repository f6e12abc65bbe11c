"""The openpi-style policy-server protocol: a WebSocket server for our policies, and a client.

Why: VLA stacks (openpi, the reference CORAL code) run the policy in its own
process and the simulator elsewhere, often in another virtualenv (LIBERO needs
mujoco 3.x and robosuite 1.4; ours runs mujoco 4). Speaking their protocol lets
``coral-eval`` evaluate any such server, and lets those stacks drive ours.

The wire protocol (what openpi's ``WebsocketPolicyServer`` speaks)::

    client connects                      server sends  msgpack(metadata dict)
    client sends msgpack(observation)    server sends  msgpack({"actions": [H, A] array, ...})
    ...                                  on a failed request: a *text* frame with the
                                         error (one line), then close 1011 (internal error)

Observations are dicts with ``prompt`` (the instruction; ``language_instruction``, the
reference CORAL server's name, is read too) and arrays: ``state`` (or openpi's
``observation/state``), optional images. Arrays travel as openpi's ``msgpack_numpy``
dicts ``{"__ndarray__": True, "data", "dtype", "shape"}``; the decoder also takes
msgpack ext type :data:`NDARRAY_EXT` (payload = msgpack ``[dtype, shape, data]``) and
``msgpack-numpy``'s ``{"nd": True, ...}``.

Every request is checked before anything runs (:func:`observation_instruction`,
:func:`observation_state`): a message that does not decode, a field of the wrong type,
dtype or shape, a non-finite state, is an :class:`ObservationError` naming the field
and what was expected, sent as the text frame; the connection closes and the server
goes on serving the others and whoever reconnects.

Our server (:class:`CoralPolicy` + :class:`PolicyServer`) routes on the instruction:
``ExpertManager.activate(prompt)`` through a :class:`manager.resolver.RegistryResolver`
(or a folder of expert files, :class:`LocalLibraryResolver`, with the same router), merges
the expert when the prompt changes, and says in every reply which expert acted
(``expert_id``, ``expert_sha256``, ``route_method``, ``route_score``), so an
evaluation job posts its numbers for the expert that really ran.

One module per part: :mod:`~sim_eval.policy_server.codec` (the wire format),
:mod:`~sim_eval.policy_server.observations` (what a request must hold),
:mod:`~sim_eval.policy_server.policy` (the policies served),
:mod:`~sim_eval.policy_server.server`, :mod:`~sim_eval.policy_server.client`, and
:mod:`~sim_eval.policy_server.jobs` (evaluation through a server).
"""

from sim_eval.policy_server.client import PolicyClient, ServerChunkPolicy, check_url
from sim_eval.policy_server.codec import NDARRAY_EXT, PROTOCOL, pack_ext, packb, unpackb
from sim_eval.policy_server.jobs import ServerEvalConfig, run_server_job
from sim_eval.policy_server.observations import (
    INSTRUCTION_KEYS,
    STATE_DTYPES,
    STATE_KEYS,
    ObservationError,
    check_observation,
    observation_instruction,
    observation_state,
)
from sim_eval.policy_server.policy import CoralPolicy, LocalLibraryResolver, ServedPolicy
from sim_eval.policy_server.server import PolicyServer, decode_request, error_frame, serving

__all__ = [
    "INSTRUCTION_KEYS",
    "NDARRAY_EXT",
    "PROTOCOL",
    "STATE_DTYPES",
    "STATE_KEYS",
    "CoralPolicy",
    "LocalLibraryResolver",
    "ObservationError",
    "PolicyClient",
    "PolicyServer",
    "ServedPolicy",
    "ServerChunkPolicy",
    "ServerEvalConfig",
    "check_observation",
    "check_url",
    "decode_request",
    "error_frame",
    "observation_instruction",
    "observation_state",
    "pack_ext",
    "packb",
    "run_server_job",
    "serving",
    "unpackb",
]
