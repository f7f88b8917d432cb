"""``disk convert-epona``: Epona's released checkpoint (+ its config file, + its DC-AE) -> our
checkpoint folder, which ``disk rollout``, ``disk triton``, ``disk serve`` and
``load_world_model("epona", checkpoint=DIR)`` then take as ``--checkpoint DIR``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="disk convert-epona",
        description="convert Epona's released world model (and its DC-AE) into a DISK-Serve checkpoint folder",
    )
    p.add_argument(
        "--checkpoint",
        required=True,
        metavar="EPONA.pkl",
        help="Epona's world-model checkpoint (torch.save file with a 'model_state_dict')",
    )
    p.add_argument(
        "--config",
        required=True,
        metavar="EPONA_CONFIG.py",
        help="Epona's config file of that checkpoint (configs/dit_config_dcae_*.py)",
    )
    p.add_argument(
        "--vae",
        default=None,
        metavar="DCAE",
        help="the DC-AE checkpoint (Epona's fine-tuned one or MIT Han Lab's dc-ae-f32c32); "
        "without it frames cannot be encoded or decoded",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the checkpoint folder to write (model.safetensors)")
    p.add_argument(
        "--dtype",
        choices=["float32", "bfloat16"],
        default=None,
        help="cast the weights (default: keep the file's dtypes)",
    )
    p.add_argument(
        "--trust-pickle",
        action="store_true",
        help="let torch.load unpickle Python objects besides tensors (only for files you trust)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .checkpoint import convert_epona, epona_checkpoint_config, expected_shapes

    t0 = time.perf_counter()
    try:
        path = convert_epona(
            args.checkpoint, args.config, args.out, vae=args.vae, dtype=args.dtype, trust_pickle=args.trust_pickle
        )
        shapes = expected_shapes(epona_checkpoint_config(args.out), args.vae is not None)
    except ValueError as e:
        print(f"disk convert-epona: error: {e}", file=sys.stderr)
        return 2
    counts: dict = {}
    for key, shape in shapes.items():
        n = 1
        for s in shape:
            n *= s
        counts[key.split(".", 1)[0]] = counts.get(key.split(".", 1)[0], 0) + n
    total = sum(counts.values())
    parts = ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in counts.items())
    print(f"wrote {path} ({total / 1e6:.1f}M parameters: {parts}) in {time.perf_counter() - t0:.1f} s")
    if args.vae is None:
        print("note: no --vae given: this checkpoint cannot encode or decode frames", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
