"""The wire names of the Triton models (declared once, in :mod:`disk_client.protocol`), and which
weights of an Epona checkpoint each Triton model holds (the server's own business)."""

from disk_client.protocol import (
    COND,
    COND_KEY,
    COND_MISS,
    CONTROLLER_S,
    FORCE,
    GRID,
    IN_FRAMES,
    IN_POSES,
    INVALID_PREFIX,
    LATENTS,
    MST_MODEL,
    OUT_FRAMES,
    OUT_STEP,
    OUT_TRACE,
    OUT_TRAJECTORY,
    POSE,
    POSES,
    RECORD,
    ROLLOUT_MODEL,
    SAMPLE,
    SAMPLER,
    THETA,
    THREADS,
    TIME,
    TRAJDIT_MODEL,
    VELOCITY,
    VISDIT_MODEL,
    WARMUP,
    X,
)

__all__ = [
    "COND",
    "COND_KEY",
    "COND_MISS",
    "CONTROLLER_S",
    "FORCE",
    "GRID",
    "IN_FRAMES",
    "IN_POSES",
    "INVALID_PREFIX",
    "LATENTS",
    "MST_MODEL",
    "OUT_FRAMES",
    "OUT_STEP",
    "OUT_TRACE",
    "OUT_TRAJECTORY",
    "POSE",
    "POSES",
    "RECORD",
    "ROLLOUT_MODEL",
    "SAMPLE",
    "SAMPLER",
    "THETA",
    "THREADS",
    "TIME",
    "TRAJDIT_MODEL",
    "VELOCITY",
    "VISDIT_MODEL",
    "WARMUP",
    "X",
    "PARTS",
    "CANCELLED_PREFIX",
]

# how the orchestrator's final response to a cancelled rollout begins (its code is CANCELLED, but
# Triton's gRPC stream carries only an error's message, so the gateway tells it by this prefix)
CANCELLED_PREFIX = "rollout cancelled: "

# the weights of an Epona checkpoint each Triton model holds (the rest stays shapes only): VisDiT's
# process also holds the MST's pose projectors, whose embedding of the first pose conditions it
PARTS = {
    "mst": ("model",),
    "trajectory": ("traj_dit",),
    "vision": ("dit", "model.yaw_projector", "model.pose_x_projector", "model.pose_y_projector"),
    "rollout": ("vae",),
}
