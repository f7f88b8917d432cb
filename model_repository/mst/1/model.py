"""Triton adapter of the MST (one forward per request, dynamic batching): see disk.triton.models."""

from disk.triton.models import NetworkModel


class TritonPythonModel(NetworkModel):
    branch = "mst"
