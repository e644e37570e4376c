"""palm-bench: latency and throughput of every serving mode (inproc, gRPC, ZeroMQ, openpi) in one run.

`palm-bench --help` explains every figure. Torch is needed only for `inproc` and the FLOP figures
(imported lazily); against a running server (`--server URL`) the bench is as torch-free as
palm_client.
"""
