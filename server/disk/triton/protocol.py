"""Names shared by the Triton models, the orchestrator and the clients (one place)."""

MST_MODEL = "mst"
TRAJDIT_MODEL = "trajdit"
VISDIT_MODEL = "visdit"
ROLLOUT_MODEL = "disk_rollout"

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

# disk_rollout (decoupled; one response per rollout step)
IN_FRAMES = "FRAMES"  # optional uint8 [B, T, H, W, 3]: the client's own context frames
IN_POSES = "POSES"  # optional fp32 [B, T, 3]: the client's own context ego motions
OUT_FRAMES = "FRAMES"  # uint8 [B, H, W, 3]
OUT_TRAJECTORY = "TRAJECTORY"  # fp32 [B, traj_len, 3] physical, relative to the current frame
OUT_STEP = "STEP"  # BYTES [1]: JSON of the step (summaries, seeding, decisions, timings)
OUT_TRACE = "TRACE"  # BYTES [1]: JSON step entry of the trace (empty unless asked)

# a rollout refused for its input (INVALID_ARG) starts with this; a streamed error carries no status
# code, so this is how a client tells "fix your request" from "the server failed"
INVALID_PREFIX = "invalid request: "

# the weights of an Epona checkpoint each Triton model holds (the rest stays shapes only): VisDiT's
# process also holds the MST's pose projectors, whose embedding of the first pose conditions it
PARTS = {
    "mst": ("model",),
    "trajectory": ("traj_dit",),
    "vision": ("dit", "model.yaw_projector", "model.pose_x_projector", "model.pose_y_projector"),
    "rollout": ("vae",),
}
