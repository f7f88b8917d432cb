"""Training of the neural world model (the ``tiny`` CPU configuration): the in-memory scene bank
(:mod:`disk.training.data`), the joint MST + TrajDiT + VisDiT trainer with Epona's chain-of-forward
(:mod:`disk.training.train`) and a one-step sanity evaluation (:mod:`disk.training.evaluate`)."""

from .data import Batch, SceneBank, training_seeds

__all__ = ["Batch", "SceneBank", "training_seeds"]
