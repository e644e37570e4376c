"""palm_client: the torch-free client of the PALM policy server.

    from palm_client import PolicyClient, ChunkExecutor, errors
    client = PolicyClient.connect("grpc://127.0.0.1:50051")    # or "zmq://127.0.0.1:5555"
    ep = client.reset("put the pineapple on the white plate ...")
    r = ep.act({"base": base_rgb, "wrist": wrist_rgb}, state)  # r.actions: float32 (3, 7)

Dependencies: numpy, grpcio, protobuf, pyzmq, msgpack, opencv-python-headless. Never torch.
"""

from palm_client import errors
from palm_client.client import ActResult, Episode, PolicyClient
from palm_client.executor import ChunkExecutor, RunSummary

__version__ = "0.1.0"
__all__ = ["ActResult", "ChunkExecutor", "Episode", "PolicyClient", "RunSummary", "errors", "__version__"]
