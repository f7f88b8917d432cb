"""Configurations of our own Epona-shaped neural world model, by name (``"tiny"``); Epona's own
networks have theirs in :mod:`disk.models.epona.config`.

``tiny`` is the CPU default: 64 x 128 frames, a learnt convolutional codec of downsampling 8 (8 x 16 =
128 tokens x 16 channels), and small networks sized so that one rollout step (1 MST forward + 100 TrajDiT + 100
VisDiT evaluations, batch 1, float32) takes about one second on a 2-core CPU.

Pose quantisation (MST pose tokens): every context frame carries the ego motion from the previous
frame, ``(x forward [m], y lateral [m], yaw [deg])``; each component is clamped to its range and
quantised uniformly into ``bins`` indices (``round((v - lo) / (hi - lo) * (bins - 1))``). The
default ranges cover a frame step at 5-10 Hz of a car: x in [-2, 14] m (up to ~70 m/s at 5 Hz,
reversing to -2 m), 512 bins (~3 cm); y in [-4, 4] m, 256 bins (~3 cm); yaw in [-30, 30] deg,
512 bins (~0.12 deg).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field


@dataclass(frozen=True)
class PoseQuant:
    """Uniform quantisation of one pose component: ``bins`` indices over ``[lo, hi]`` (clamped)."""

    lo: float
    hi: float
    bins: int


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the neural world model. ``codec`` is ``"patch"`` (pixel patches of
    ``patch_size``, ``3 * p * p`` channels) or ``"conv"`` (the learnt convolutional autoencoder
    of :class:`disk.models.codec.ConvCodec`, downsampling ``patch_size`` = 2 ** (stages - 1),
    ``latent_channels`` channels, stage widths ``codec_widths``; its weights are in the checkpoint)."""

    name: str
    image_size: tuple[int, int]
    patch_size: int
    codec: str = "patch"
    latent_channels: int = 192
    codec_widths: tuple[int, ...] = ()
    context_frames: int = 10
    traj_len: int = 15
    mlp_ratio: float = 4.0
    rope_theta: float = 10000.0
    # MST
    mst_width: int = 128
    mst_heads: int = 4
    mst_depth: int = 2
    # how many of the latest context frames the MST reads (0: all ``context_frames``); the window
    # at the interface stays ``context_frames`` long
    mst_frames: int = 0
    # VisDiT
    vis_width: int = 128
    vis_heads: int = 4
    vis_double: int = 2
    vis_single: int = 2
    # TrajDiT (cond_dim: width of its timestep conditioning vector, which drives the adaLN)
    traj_width: int = 64
    traj_heads: int = 2
    traj_double: int = 1
    traj_single: int = 1
    traj_cond_dim: int = 64
    # what VisDiT's output head predicts: "velocity" (data - noise, as Epona) or "data" (the clean
    # latent, turned into the velocity (data - x_t) / (1 - t) at the interface). With a pixel
    # codec whose 192 channels exceed the network width, a velocity head cannot remove the noise of
    # every channel; a data head only has to produce the (low-rank) frame.
    vis_target: str = "velocity"
    # with a data head: predict the next latent as the last context latent plus a correction (the
    # network starts from copying the last frame); VisDiT also reads the last latent token by token
    vis_residual: bool = False
    # what TrajDiT's head predicts: "velocity" (data - noise, as Epona) or "cv_residual": the
    # future poses as the constant-velocity extrapolation of the context's last motion plus a
    # correction, in units of ``traj_residual_scale`` (x [m], y [m], yaw [deg] at the last
    # horizon, linear in the horizon), turned into a velocity at the interface; TrajDiT also reads
    # the constant-velocity poses
    traj_target: str = "velocity"
    traj_residual_scale: tuple[float, float, float] = (2.0, 1.0, 5.0)
    # how many of the context's latest frame-to-frame motions TrajDiT reads unquantised, in its
    # adaLN conditioning (0: none; needs cv_residual): the MST's pose tokens quantise a motion to
    # 3 cm and 0.12 deg, coarser than the change of motion between frames in our world (1.2 cm and
    # 0.12 deg standard deviation), so acceleration and a changing curvature do not reach TrajDiT
    # through them (see :func:`disk.models.poses.motion_features`)
    traj_motion: int = 0
    # pose quantisation of the MST pose tokens (physical units of the frame-to-frame ego motion)
    pose_x: PoseQuant = field(default_factory=lambda: PoseQuant(-2.0, 14.0, 512))
    pose_y: PoseQuant = field(default_factory=lambda: PoseQuant(-4.0, 4.0, 256))
    pose_yaw: PoseQuant = field(default_factory=lambda: PoseQuant(-30.0, 30.0, 512))

    def __post_init__(self) -> None:
        h, w = self.image_size
        p = self.patch_size
        if self.codec not in ("patch", "conv"):
            raise ValueError(f"unknown codec {self.codec!r} (expected 'patch' or 'conv')")
        if self.codec == "conv" and 2 ** (len(self.codec_widths) - 1) != p:
            raise ValueError(
                f"a conv codec of downsampling {p} needs {p.bit_length()} stage widths, "
                f"config has {list(self.codec_widths)}"
            )
        if p <= 0 or h % p or w % p:
            raise ValueError(f"image size {h}x{w} is not divisible by patch size {p}")
        if self.codec == "patch" and self.latent_channels != 3 * p * p:
            raise ValueError(f"a patch codec of patch {p} has {3 * p * p} channels, config says {self.latent_channels}")
        if not 0 <= self.mst_frames <= self.context_frames:
            raise ValueError(f"mst_frames must be in [0, {self.context_frames}], got {self.mst_frames}")
        if self.vis_target not in ("velocity", "data"):
            raise ValueError(f"unknown vis_target {self.vis_target!r} (expected 'velocity' or 'data')")
        if self.vis_residual and self.vis_target != "data":
            raise ValueError("vis_residual needs vis_target 'data'")
        if self.traj_target not in ("velocity", "cv_residual"):
            raise ValueError(f"unknown traj_target {self.traj_target!r} (expected 'velocity' or 'cv_residual')")
        if not 0 <= self.traj_motion <= self.context_frames:
            raise ValueError(f"traj_motion must be in [0, {self.context_frames}], got {self.traj_motion}")
        if self.traj_motion and self.traj_target != "cv_residual":
            raise ValueError("traj_motion needs traj_target 'cv_residual'")
        for prefix in ("mst", "vis", "traj"):
            width, heads = getattr(self, f"{prefix}_width"), getattr(self, f"{prefix}_heads")
            if width % heads or (width // heads) % 4:
                raise ValueError(f"{prefix}: width {width} / heads {heads} must give a head dim divisible by 4")

    @property
    def grid(self) -> tuple[int, int]:
        """The latent token grid ``(rows, cols)``."""
        return (self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size)

    @property
    def tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig fields: {sorted(unknown)}")
        d = dict(d)
        d["image_size"] = tuple(d["image_size"])
        for k in ("codec_widths", "traj_residual_scale"):
            if k in d:
                d[k] = tuple(d[k])
        for k in ("pose_x", "pose_y", "pose_yaw"):
            if k in d and isinstance(d[k], dict):
                d[k] = PoseQuant(**d[k])
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> ModelConfig:
        return cls.from_dict(json.loads(s))


CONFIGS: dict[str, ModelConfig] = {
    # CPU default: ~1 s per rollout step (1 MST + 100 TrajDiT + 100 VisDiT, batch 1, float32). The
    # frame codec is the learnt convolutional autoencoder (downsampling 8, 16 channels: 8 x 16
    # tokens); VisDiT predicts the next latent as a correction of the last one, TrajDiT the
    # future poses as a correction of the constant-velocity extrapolation.
    "tiny": ModelConfig(
        name="tiny",
        image_size=(64, 128),
        patch_size=8,
        codec="conv",
        latent_channels=16,
        codec_widths=(32, 64, 128, 128),
        mst_width=128,
        mst_heads=4,
        mst_depth=2,
        mst_frames=4,
        vis_width=128,
        vis_heads=4,
        vis_double=2,
        vis_single=2,
        traj_width=64,
        traj_heads=2,
        traj_double=1,
        traj_single=1,
        traj_cond_dim=32,
        vis_target="data",
        vis_residual=True,
        traj_target="cv_residual",
    ),
}


def get_config(name: str | ModelConfig) -> ModelConfig:
    """The configuration called ``name`` (a :class:`ModelConfig` is returned as it is)."""
    if isinstance(name, ModelConfig):
        return name
    try:
        return CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}") from None
