"""Client of the DISK-Serve gateway and of Triton (filled by the gateway/client issue)."""

__version__ = "0.1.0"
