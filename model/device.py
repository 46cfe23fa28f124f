"""Which torch device to run on: the one home of `auto` for training, evaluation and the service."""

import os

import torch
import torch.distributed as dist


def pick_device(name: str = "auto") -> torch.device:
    """`auto`: CUDA when present, else the CPU; `cpu` or `cuda` as given. Under torchrun a CUDA
    device is the process's own GPU (LOCAL_RANK)."""
    if name not in ("auto", "cpu", "cuda"):
        raise ValueError(f"unknown device {name!r} (auto, cpu or cuda)")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and dist.is_available() and dist.is_initialized():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)
