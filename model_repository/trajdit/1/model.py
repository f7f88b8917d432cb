"""Triton adapter of TrajDiT (a branch's sampling or one evaluation per request, dynamic batching): see disk.triton.models."""

from disk.triton.models import NetworkModel


class TritonPythonModel(NetworkModel):
    branch = "trajectory"
