"""Triton adapter of VisDiT (one evaluation per request, dynamic batching): see disk.triton.models."""

from disk.triton.models import NetworkModel


class TritonPythonModel(NetworkModel):
    branch = "vision"
