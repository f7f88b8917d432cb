"""Epona's networks, written by us, state-dict compatible with Epona's released checkpoints:
the MST (Epona's SpatialTemporalTransformer), VisDiT (FluxDiT), TrajDiT and the temporal-aware
DC-AE, configured by :class:`~disk.models.epona.config.EponaConfig`."""
