"""Checkpoints of a :class:`~disk.models.neural.NeuralWorldModel` as safetensors files.

The file holds every weight (keys ``mst.*``, ``traj.*``, ``vis.*``, float32) and, in its metadata,
the :class:`~disk.models.config.ModelConfig` as JSON (``"config"``) and a format tag, so a
checkpoint alone rebuilds the model. Any problem on loading (missing file, not a safetensors file,
no config, missing/unexpected keys, wrong shapes) raises :class:`ValueError`.
"""

from __future__ import annotations

import os

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import ModelConfig
from .keys import check_state_dict
from .neural import NeuralWorldModel

FORMAT = "disk-neural-v1"


def save_checkpoint(model: NeuralWorldModel, path: str | os.PathLike) -> None:
    """Writes the weights of ``model`` and its configuration to ``path``."""
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "config": model.config.to_json(), "name": model.name}
    save_file(tensors, os.fspath(path), metadata=meta)


def _read(path: str, tensors: bool) -> tuple[ModelConfig, dict]:
    """The model config stored in ``path`` and, if asked, its tensors (else an empty dict)."""
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        with safe_open(path, framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            out = {k: f.get_tensor(k) for k in f.keys()} if tensors else {}
    except Exception as e:  # safetensors raises its own error types on corrupt files
        raise ValueError(f"checkpoint {path!r} is not a readable safetensors file: {e}") from e
    if meta.get("format") != FORMAT or "config" not in meta:
        raise ValueError(
            f"checkpoint {path!r} has no DISK model config in its metadata (format "
            f"{meta.get('format')!r}, expected {FORMAT!r})"
        )
    try:
        return ModelConfig.from_json(meta["config"]), out
    except Exception as e:
        raise ValueError(f"checkpoint {path!r} has an invalid model config: {e}") from e


def checkpoint_config(path: str | os.PathLike) -> ModelConfig:
    """The model configuration stored at ``path``, without reading its weights."""
    return _read(os.fspath(path), tensors=False)[0]


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> NeuralWorldModel:
    """Rebuilds the model stored at ``path`` on ``device``."""
    path = os.fspath(path)
    cfg, tensors = _read(path, tensors=True)

    model = NeuralWorldModel(cfg, "meta")
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    check_state_dict(tensors, expected, f"checkpoint {path!r} (config {cfg.name!r})")

    for prefix, net in model.networks().items():
        sd = {k[len(prefix) + 1 :]: v.float() for k, v in tensors.items() if k.startswith(prefix + ".")}
        net.load_state_dict(sd, strict=True, assign=True)
        net.requires_grad_(False)
    return model.to(device)
