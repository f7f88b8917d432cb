"""The wire names of the network models, which only the orchestrator and the branch models exchange
(server-internal), and which weights of an Epona checkpoint each model holds. Those of
``disk_rollout``, which clients call, are the client's: :mod:`disk_client.protocol`."""

# -- the network models and the tensors the orchestrator and they exchange (server-internal: a
# client calls only disk_rollout, whose tensors are the client protocol's)
MST_MODEL = "mst"
TRAJDIT_MODEL = "trajdit"
VISDIT_MODEL = "visdit"

# network models (batched: the first dimension is the batch)
LATENTS = "LATENTS"  # mst input, fp32 [T, tokens, C]
POSES = "POSES"  # mst input, fp32 [T, 3]
COND = "COND"  # mst output / branch input, fp32 [D]: the packed conditioning
X = "X"  # branch input, fp32 [..] the noisy latent
TIME = "T"  # branch input, fp32 [1]
POSE = "POSE"  # visdit input, fp32 [3] the first predicted pose (normalised)
VELOCITY = "V"  # branch output
# branch input, int64 [2] per sample: [conditioning id, sample] naming a COND row the model process
# keeps (disk.triton.condcache); sent with COND the row is stored, sent alone it is looked up
COND_KEY = "CKEY"
# the error a branch model answers when it does not hold a named COND row: resend with COND
COND_MISS = "COND cache miss"
# a branch model also samples its whole branch in one request (the orchestrator's ``triton_sampling``
# ``per_branch``): X is then the initial noise, with COND (no CKEY), POSE (visdit) and these; T absent
SAMPLER = "SAMPLER"  # BYTES [1]: JSON of the request's DISK settings (DiskConfig)
GRID = "GRID"  # fp64 [K + 1]: the time grid
WARMUP = "WARMUP"  # int64 [1]: the sample's seeded W_s
THETA = "THETA"  # fp64 [1]: the sample's seeded theta_s
FORCE = "FORCE"  # bool [K]: visdit: the computes the gate forces (absent: no gate)
# any network model, optional int64 [1]: the torch threads to compute this request with (absent or 0:
# the model's own ``threads``; a dynamic batch takes the largest asked)
THREADS = "THREADS"
# a sampling request's name for cancelling it, optional int64 [1] (the same in every row): a request to
# the same branch model with CANCEL (int64 [1], the ticket) alone stops that sampling at its next
# diffusion step (the orchestrator's way: Triton 2.51 cannot cancel a BLS request)
TICKET = "TICKET"
CANCEL = "CANCEL"
# the start of a branch model's error for a sampling that was cancelled (code CANCELLED)
SAMPLING_CANCELLED = "sampling cancelled"
# the start of a branch model's error past branch_max_queue (code UNAVAILABLE)
BRANCH_BUSY = "branch model busy"
SAMPLE = "SAMPLE"  # branch output, fp32 [..]: the clean sample
RECORD = "RECORD"  # branch output, fp32 [12, K]: what the controller did (BranchRecord.pack)
CONTROLLER_S = "CONTROLLER_S"  # branch output, fp64 [1]: the controller's own seconds (the request's)


__all__ = [
    "BRANCH_BUSY",
    "CANCEL",
    "COND",
    "COND_KEY",
    "COND_MISS",
    "CONTROLLER_S",
    "FORCE",
    "GRID",
    "LATENTS",
    "MST_MODEL",
    "POSE",
    "POSES",
    "RECORD",
    "SAMPLE",
    "SAMPLER",
    "SAMPLING_CANCELLED",
    "THETA",
    "THREADS",
    "TICKET",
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
    "drive": ("vae",),  # the driving orchestrator decodes its frames too
}
