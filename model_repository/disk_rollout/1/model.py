"""Triton adapter of the DISK BLS orchestrator (decoupled, async): see disk.triton.models."""

from disk.triton.models import RolloutModel


class TritonPythonModel(RolloutModel):
    pass
