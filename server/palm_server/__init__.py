"""PALM policy server: a stateful, micro-batching service over gRPC, ZeroMQ and websocket.

`PolicyServer(policy, ServerConfig(...)).start()` serves any object with the `palm.policy` API;
`palm-serve` (palm_server.cli) builds one from a checkpoint or a preset.
"""

__version__ = "0.1.0"

from palm_server.config import ServerConfig  # noqa: E402
from palm_server.server import PolicyServer  # noqa: E402

__all__ = ["PolicyServer", "ServerConfig", "__version__"]
