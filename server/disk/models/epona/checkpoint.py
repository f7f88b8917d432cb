"""Epona checkpoints: converting Epona's released files into ours, and loading ours.

Epona releases a world model as a ``torch.save`` file whose ``"model_state_dict"`` holds the MST
under ``module.model.``, VisDiT under ``module.dit.`` and TrajDiT under ``module.traj_dit.``
(``module.`` from DistributedDataParallel; files saved without it are accepted too), a Python config
file (``configs/dit_config_dcae_*.py``) and, separately, its DC-AE.

Ours is a folder holding ``model.safetensors``: keys ``model.*``, ``dit.*``, ``traj_dit.*`` and, when
the DC-AE was given, ``vae.*``; the metadata carries a format tag and the :class:`EponaConfig` as
JSON, so the folder alone rebuilds the model. Every key is checked against the networks the config
builds: missing, unexpected and mis-shaped keys are listed in a :class:`ValueError` (nothing is
loaded partially).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ..keys import check_state_dict, listing
from .config import EponaConfig, read_epona_config
from .model import PREFIXES, VAE_PREFIX, EponaWorldModel, resolve_dtype

FORMAT = "disk-epona-v1"
WEIGHTS_FILE = "model.safetensors"


def expected_shapes(cfg: EponaConfig, with_vae: bool) -> dict[str, tuple]:
    model = EponaWorldModel(cfg, "meta", torch.float32, with_vae=with_vae)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


# -- reading Epona's files ---------------------------------------------------------------------------
def _torch_load(path: str, trust_pickle: bool):
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle, mmap=True)
    except RuntimeError as e:
        if "mmap" not in str(e):
            raise ValueError(f"checkpoint {path!r} cannot be read by torch.load: {e}") from e
        # a file in torch's legacy (non-zip) format cannot be memory-mapped
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as e:  # unpickling errors come in many types
        hint = (
            " (it holds Python objects besides tensors: pass --trust-pickle if you trust its source)"
            if "weights_only" in str(e) or "Unsupported global" in str(e)
            else ""
        )
        raise ValueError(f"checkpoint {path!r} cannot be read by torch.load{hint}: {e}") from e


def read_epona_state_dict(path: str | os.PathLike, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """The world-model weights of an Epona checkpoint, keys renamed to ours (``model.*``, ``dit.*``,
    ``traj_dit.*``). Anything else in the state dict is an error naming the keys."""
    path = os.fspath(path)
    obj = _torch_load(path, trust_pickle)
    if isinstance(obj, dict) and "model_state_dict" in obj:
        obj = obj["model_state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"checkpoint {path!r} holds no state dict (expected a 'model_state_dict' of tensors)")
    out: dict[str, torch.Tensor] = {}
    foreign = []
    for key, value in obj.items():
        k = key[len("module.") :] if key.startswith("module.") else key
        prefix = k.split(".", 1)[0]
        if prefix in PREFIXES:
            out[k] = value
        else:
            foreign.append(key)
    if foreign:
        raise ValueError(
            f"checkpoint {path!r} has {len(foreign)} keys outside Epona's networks "
            f"(module.model., module.dit., module.traj_dit.): {listing(foreign)}"
        )
    absent = [p for p in PREFIXES if not any(k.startswith(p + ".") for k in out)]
    if absent:
        names = {
            "model": "MST (module.model.)",
            "dit": "VisDiT (module.dit.)",
            "traj_dit": "TrajDiT (module.traj_dit.)",
        }
        raise ValueError(f"checkpoint {path!r} has no {', no '.join(names[p] for p in absent)}")
    return out


def convert_epona(
    checkpoint: str | os.PathLike,
    config: str | os.PathLike | EponaConfig,
    out: str | os.PathLike,
    vae: str | os.PathLike | None = None,
    dtype: str | None = None,
    trust_pickle: bool = False,
) -> Path:
    """Epona's checkpoint (+ config file, + optionally its DC-AE) -> our checkpoint folder ``out``.
    ``dtype``: ``None`` keeps the file's dtypes, else ``"float32"`` / ``"bfloat16"``. Returns the
    path of the written weights file."""
    cfg = config if isinstance(config, EponaConfig) else read_epona_config(config)
    tensors = read_epona_state_dict(checkpoint, trust_pickle)
    if vae is not None:
        from .dcae import dcae_architecture, load_dcae_state_dict

        dcae = load_dcae_state_dict(
            vae,
            temporal_frames=cfg.temporal_patch_size,
            encoder_temporal=cfg.add_encoder_temporal,
            decoder_temporal=cfg.add_decoder_temporal,
        )
        arch = dcae_architecture(dcae.state_dict())
        if arch["latent_channels"] != cfg.vae_embed_dim:
            raise ValueError(
                f"--vae: the DC-AE has {arch['latent_channels']} latent channels, the config's "
                f"vae_embed_dim is {cfg.vae_embed_dim}"
            )
        # ours records the DC-AE as it is (MIT Han Lab's has no temporal blocks)
        cfg = dataclasses.replace(
            cfg,
            dcae_widths=tuple(arch["widths"]),
            dcae_encoder_depths=tuple(arch["encoder_depths"]),
            dcae_decoder_depths=tuple(arch["decoder_depths"]),
            add_encoder_temporal=dcae.encoder_temporal,
            add_decoder_temporal=dcae.decoder_temporal,
        )
        for k, v in dcae.state_dict().items():
            tensors[f"{VAE_PREFIX}.{k}"] = v
    check_state_dict(tensors, expected_shapes(cfg, vae is not None), f"checkpoint {os.fspath(checkpoint)!r}")
    cast = None if dtype is None else resolve_dtype(dtype, torch.device("cpu"))
    tensors = {
        k: (v.to(cast) if cast is not None and v.is_floating_point() else v).contiguous() for k, v in tensors.items()
    }
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT,
        "config": cfg.to_json(),
        "has_vae": json.dumps(vae is not None),
        "source": json.dumps({"checkpoint": Path(checkpoint).name, "vae": Path(vae).name if vae else None}),
    }
    target = folder / WEIGHTS_FILE
    tmp = folder / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, os.fspath(tmp), metadata=meta)
    os.replace(tmp, target)
    return target


def save_epona_checkpoint(model: EponaWorldModel, out: str | os.PathLike) -> Path:
    """Our checkpoint folder of ``model`` (its weights as they are)."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {
        "format": FORMAT,
        "config": model.config.to_json(),
        "has_vae": json.dumps(model.has_vae),
        "source": json.dumps({"checkpoint": None, "vae": None}),
    }
    save_file(tensors, os.fspath(folder / WEIGHTS_FILE), metadata=meta)
    return folder / WEIGHTS_FILE


# -- reading ours --------------------------------------------------------------------------------
def weights_file(path: str | os.PathLike) -> str:
    """The weights file of a checkpoint given as its folder or as the file itself."""
    p = Path(path)
    return os.fspath(p / WEIGHTS_FILE if p.is_dir() else p)


def read_metadata(path: str | os.PathLike) -> dict | None:
    """The metadata of our Epona checkpoint at ``path`` or ``None`` when it is not one (a missing
    or unreadable file raises ``ValueError``)."""
    f = weights_file(path)
    if not os.path.isfile(f):
        raise ValueError(
            f"checkpoint {os.fspath(path)!r} does not exist"
            + (f" (no {WEIGHTS_FILE} in the folder)" if Path(path).is_dir() else "")
        )
    try:
        with safe_open(f, framework="pt", device="cpu") as fh:
            meta = fh.metadata() or {}
    except Exception as e:
        raise ValueError(f"checkpoint {f!r} is not a readable safetensors file: {e}") from e
    return meta if meta.get("format") == FORMAT else None


def epona_checkpoint_config(path: str | os.PathLike) -> EponaConfig:
    meta = read_metadata(path)
    if meta is None:
        raise ValueError(f"checkpoint {os.fspath(path)!r} is not an Epona checkpoint (format {FORMAT!r})")
    try:
        return EponaConfig.from_json(meta["config"])
    except Exception as e:
        raise ValueError(f"checkpoint {os.fspath(path)!r} has an invalid Epona config: {e}") from e


def load_epona_checkpoint(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    dtype: str | torch.dtype | None = None,
    compile: bool = False,
    parts: Sequence[str] | None = None,
) -> EponaWorldModel:
    """Rebuilds the model stored at ``path`` (folder or file) on ``device`` in ``dtype``.

    ``parts``: what to load, as key prefixes (``model``, ``dit``, ``traj_dit``, ``vae``, or a
    submodule such as ``model.yaw_projector``; default everything); the rest stays shapes on the
    meta device, so a Triton process serving one network holds only that network's weights. Every
    key of the file is checked all the same."""
    cfg = epona_checkpoint_config(path)
    meta = read_metadata(path)
    assert meta is not None  # epona_checkpoint_config raised otherwise
    has_vae = json.loads(meta.get("has_vae", "false"))
    f = weights_file(path)
    device = torch.device(device)
    every = PREFIXES + ((VAE_PREFIX,) if has_vae else ())
    wanted = tuple(every) if parts is None else tuple(parts)
    unknown = [p for p in wanted if p.split(".", 1)[0] not in PREFIXES + (VAE_PREFIX,)]
    if unknown:
        raise ValueError(f"parts: unknown networks {unknown} (known: {', '.join(PREFIXES + (VAE_PREFIX,))})")
    # a checkpoint without a DC-AE: "vae" asks for nothing (its codec says why it cannot decode)

    def _wanted(key: str) -> bool:
        return any(key == p or key.startswith(p + ".") for p in wanted)

    # the networks' shapes on the meta device: what every key of the file is checked against
    model = EponaWorldModel(cfg, "meta", dtype=resolve_dtype(dtype, device), with_vae=has_vae, compile=compile)
    model.device = device
    with safe_open(f, framework="pt", device="cpu") as fh:
        shapes = {k: tuple(fh.get_slice(k).get_shape()) for k in fh.keys()}
        check_state_dict(
            {k: torch.empty(s, device="meta") for k, s in shapes.items()},
            {k: tuple(v.shape) for k, v in model.state_dict().items()},
            f"checkpoint {f!r}",
        )
        tensors = {k: fh.get_tensor(k) for k in shapes if _wanted(k)}
    loaded = {}
    for prefix, net in model.networks().items():
        sd = {
            k[len(prefix) + 1 :]: v.to(device, model.dtype) if v.is_floating_point() else v.to(device)
            for k, v in tensors.items()
            if k.startswith(prefix + ".")
        }
        if not sd:
            continue  # not wanted here: shapes only
        whole = len(sd) == len(net.state_dict())
        net.load_state_dict(sd, strict=whole, assign=True)
        net.requires_grad_(False)
        if whole:
            loaded[prefix] = net
    left = [f"{p}.{n}" for p, net in loaded.items() for n, b in net.named_buffers() if b.is_meta]
    if left:
        raise AssertionError(f"buffers not restored from the checkpoint: {left[:5]}")
    return model
