"""DISK-Serve: Dynamic Inference SKipping around an Epona-style driving world model.

Layers (each its own subpackage):
- ``disk.orchestration``: the DISK controller, the sampler and the rollout engine (no transport code);
- ``disk.models``: MST, VisDiT, TrajDiT, the frame codec and the analytic backend;
- ``disk.world``: the synthetic driving world that provides contexts;
- ``disk.settings``: the service settings (the wire contract is the client's, ``disk_client.protocol``).
"""

__version__ = "0.1.0"
