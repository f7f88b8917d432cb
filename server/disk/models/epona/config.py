"""The configuration of an Epona world model, in Epona's own field names.

Epona configures its networks with a Python file (``configs/dit_config_dcae_*.py``: plain
assignments). :class:`EponaConfig` holds the fields of that file that shape the networks, the
pose tokenizer and the trajectory normalisation; :func:`read_epona_config` reads them from such a
file without executing it (every value must be a literal). Derived sizes (latent grid, token
counts, the widths Epona passes to each network) are properties, named as in Epona's
``TrainTransformersDiT``.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import os
from dataclasses import dataclass


@dataclass(frozen=True)
class EponaConfig:
    """Epona's model fields (defaults: the nuPlan release, ``dit_config_dcae_nuplan.py``)."""

    image_size: tuple[int, int] = (512, 1024)
    # DC-AE latent: channels and spatial downsampling; ``patch_size`` latent pixels per token side
    vae_embed_dim: int = 32
    downsample_size: int = 32
    patch_size: int = 1
    add_encoder_temporal: bool = False
    add_decoder_temporal: bool = True
    temporal_patch_size: int = 6
    # the DC-AE body (Epona's file does not set these: its f32c32 is fixed; ours records the widths
    # and depths a converted DC-AE has, so reduced-width DC-AEs convert too)
    dcae_widths: tuple[int, ...] = (128, 256, 512, 512, 1024, 1024)
    dcae_encoder_depths: tuple[int, ...] = (0, 4, 8, 2, 2, 2)
    dcae_decoder_depths: tuple[int, ...] = (0, 5, 10, 2, 2, 2)
    # MST (Epona's SpatialTemporalTransformer): [MST blocks, VisDiT double blocks, VisDiT single]
    condition_frames: int = 10
    n_layer: tuple[int, int, int] = (12, 6, 6)
    n_head: int = 16
    n_embd: int = 2048
    block_size: int = 1
    pose_x_vocab_size: int = 128
    pose_y_vocab_size: int = 128
    yaw_vocab_size: int = 512
    # VisDiT (Epona's FluxDiT)
    n_embd_dit: int = 2048
    n_head_dit: int = 16
    axes_dim_dit: tuple[int, ...] = (16, 56, 56)
    # TrajDiT: [double blocks, single blocks]
    traj_len: int = 15
    n_layer_traj: tuple[int, int] = (1, 1)
    n_embd_dit_traj: int = 1024
    n_head_dit_traj: int = 8
    axes_dim_dit_traj: tuple[int, ...] = (16, 56, 56)
    # trajectory normalisation (x -> 2x / pose_x_bound - 1, y -> y / pose_y_bound, yaw -> yaw / yaw_bound)
    pose_x_bound: float = 50.0
    pose_y_bound: float = 10.0
    yaw_bound: float = 12.0
    num_sampling_steps: int = 100
    downsample_fps: int = 5

    def __post_init__(self) -> None:
        h, w = self.image_size
        f = self.downsample_size * self.patch_size
        if h % f or w % f:
            raise ValueError(f"image_size {h}x{w} is not divisible by downsample_size * patch_size = {f}")
        for width, heads, axes, name in (
            (self.n_embd_dit, self.n_head_dit, self.axes_dim_dit, "dit"),
            (self.n_embd_dit_traj, self.n_head_dit_traj, self.axes_dim_dit_traj, "dit_traj"),
        ):
            if width % heads or width // heads != sum(axes):
                raise ValueError(
                    f"n_embd_{name} {width} / n_head_{name} {heads} must equal sum(axes_dim_{name}) = {sum(axes)}"
                )
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd {self.n_embd} is not divisible by n_head {self.n_head}")

    # -- sizes derived as Epona derives them -------------------------------------------------------
    @property
    def latent_hw(self) -> tuple[int, int]:
        """``(h, w)``: the token grid of one frame."""
        f = self.downsample_size * self.patch_size
        return (self.image_size[0] // f, self.image_size[1] // f)

    @property
    def img_token_size(self) -> int:
        return self.latent_hw[0] * self.latent_hw[1]

    @property
    def vae_emb_dim(self) -> int:
        """Channels of one image token: ``vae_embed_dim * patch_size ** 2``."""
        return self.vae_embed_dim * self.patch_size**2

    @property
    def pose_token_size(self) -> int:
        return 2 * self.block_size

    @property
    def yaw_token_size(self) -> int:
        return self.block_size

    @property
    def traj_token_size(self) -> int:
        """Channels of one trajectory token (x, y, yaw)."""
        return self.pose_token_size + self.yaw_token_size

    @property
    def total_token_size(self) -> int:
        """Tokens of one frame in the MST: image tokens + pose tokens + yaw token."""
        return self.img_token_size + self.pose_token_size + self.yaw_token_size

    # -- (de)serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> EponaConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown EponaConfig fields: {sorted(unknown)}")
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> EponaConfig:
        return cls.from_dict(json.loads(s))


# A reduced width of the same architecture (64 x 128 frames, a 2 x 4 latent grid): builds in a
# fraction of a second; for the equivalence tests and the CPU smoke run of ``make bench-gpu``.
SMALL = EponaConfig(
    image_size=(64, 128),
    n_layer=(2, 1, 1),
    n_head=4,
    n_embd=64,
    n_embd_dit=64,
    n_head_dit=4,
    axes_dim_dit=(4, 6, 6),
    n_layer_traj=(1, 1),
    n_embd_dit_traj=32,
    n_head_dit_traj=2,
    axes_dim_dit_traj=(4, 6, 6),
    num_sampling_steps=10,
    dcae_widths=(8, 16, 32, 32, 64, 64),
    dcae_encoder_depths=(0, 1, 1, 1, 1, 1),
    dcae_decoder_depths=(0, 1, 2, 1, 1, 1),
)


def read_epona_config(path: str | os.PathLike) -> EponaConfig:
    """The :class:`EponaConfig` of an Epona config file (its fields that shape the model; the rest,
    such as data paths and training settings, are ignored). The file is parsed, not executed."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read(), filename=path)
    except OSError as e:
        raise ValueError(f"config {path!r} cannot be read: {e}") from e
    except SyntaxError as e:
        raise ValueError(f"config {path!r} is not a Python config file: {e}") from e
    fields = {f.name for f in dataclasses.fields(EponaConfig)}
    values = {}
    for node in tree.body:
        if not isinstance(node, ast.Assign):
            continue
        for target in node.targets:
            if isinstance(target, ast.Name) and target.id in fields:
                try:
                    values[target.id] = ast.literal_eval(node.value)
                except ValueError:
                    raise ValueError(f"config {path!r}: {target.id} is not a literal (line {node.lineno})") from None
    if not values:
        raise ValueError(f"config {path!r} sets none of Epona's model fields")
    try:
        return EponaConfig.from_dict(values)
    except (TypeError, ValueError) as e:
        raise ValueError(f"config {path!r}: {e}") from e
