#!/usr/bin/env python3
"""Turn a checkpoint of the official LaneGCN implementation (a torch pickle holding a
`state_dict`) into a safetensors file with the official parameter names, which
`lanegcn eval --checkpoint OUT.safetensors` reads as it is, and `lanegcn train --init
OUT.safetensors` starts a new run (fine-tuning) from.

    pip install torch safetensors
    python3 tools/convert_official_checkpoint.py 36.000.ckpt official.safetensors
"""
import sys

import torch
from safetensors.torch import save_file


def main(src: str, dst: str) -> None:
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    # Strip a DataParallel/DistributedDataParallel "module." prefix if the run used one.
    tensors = {k.removeprefix("module."): v.detach().float().contiguous() for k, v in state.items()}
    save_file(tensors, dst)
    n = sum(t.numel() for t in tensors.values())
    print(f"wrote {len(tensors)} tensors ({n} parameters) to {dst}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
