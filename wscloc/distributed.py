"""Data-parallel training over several processes started by torchrun.

``torchrun --nproc_per_node N -m wscloc nerf RUN`` (or ``wscloc nerf RUN --nproc N``, which
starts torchrun) runs N copies of the command.  Each copy calls :func:`start`, which joins the
process group torchrun describes in the environment (NCCL on GPUs, one GPU per process by its
LOCAL_RANK; gloo on CPUs).  The trainers then draw the same global batch on every rank from
the same seeded generator, each rank trains on its :func:`shard` of it, and PyTorch's
DistributedDataParallel (:func:`data_parallel`) averages the gradients during backward, so
every rank takes the same optimiser step and the parameters stay identical.  Only rank 0
writes (checkpoints, logs, outputs); the others wait for it at a barrier where they need what
it wrote.  Outside torchrun every helper here is a no-op and the code runs as one process.
"""

from __future__ import annotations

import atexit
import os
from typing import Callable, TypeVar

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from .errors import WsclocError

T = TypeVar("T")


def launched_world_size() -> int:
    """How many processes torchrun started for this command (1 outside torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_distributed() -> bool:
    """True once this process is one of several in an initialised process group."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's rank: the process group's once joined, torchrun's RANK before, 0 alone."""
    return dist.get_rank() if is_distributed() else int(os.environ.get("RANK", "0"))


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    """Whether this process is the one that writes (rank 0, or the only process)."""
    return rank() == 0


def start(device: torch.device) -> torch.device:
    """Join torchrun's process group when this process is one of several (once per process);
    returns the device this rank computes on: on CUDA the GPU of its LOCAL_RANK, else
    ``device``.  A CUDA device with another index is a WsclocError then: each process needs a
    GPU of its own."""
    if launched_world_size() <= 1:
        return device
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device.index not in (None, local):
            raise WsclocError(f"--device {device}: names one GPU, but {launched_world_size()} processes need one "
                              f"each; pass --device cuda (CUDA_VISIBLE_DEVICES chooses which GPUs)")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        if device.type == "cuda":
            dist.init_process_group("nccl", device_id=device)
        else:
            dist.init_process_group("gloo")
        atexit.register(_leave)
    return device


def _leave() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def on_main(fn: Callable[..., T], *args, **kwargs) -> T | None:
    """``fn(*args, **kwargs)`` on rank 0 alone (a write), then every rank waits until it is done;
    fn's result on rank 0, None on the others."""
    result = fn(*args, **kwargs) if is_main() else None
    barrier()
    return result


def main_first(fn: Callable[[], T]) -> T:
    """``fn()`` on rank 0 first, then on the other ranks: rank 0 computes and caches what the
    others then read from its cache instead of all writing the same files at once."""
    if not is_distributed():
        return fn()
    result = fn() if is_main() else None
    dist.barrier()
    return fn() if not is_main() else result


def shard(x: T) -> T:
    """This rank's share of a global batch (a tensor or array, split along its first axis): the
    rows rank, rank + N, rank + 2N, ... of N ranks, so that each share mixes the batch's frames
    and kinds of rows as the whole batch does.  None and the whole batch outside torchrun pass."""
    if x is None or not is_distributed():
        return x
    return x[rank()::world_size()]


def data_parallel(module: torch.nn.Module, device: torch.device,
                  find_unused_parameters: bool = False) -> torch.nn.Module:
    """``module`` in DistributedDataParallel when there are several ranks (call it, not
    ``module``, for the forward pass whose backward must average the gradients across ranks);
    ``module`` itself otherwise."""
    if not is_distributed():
        return module
    return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None,
                                   find_unused_parameters=find_unused_parameters)


def mean_record(record: dict) -> dict:
    """A log record with every number replaced by its mean over the ranks that have it (each
    rank measured its own share of the batch); other values as rank 0 has them."""
    if not is_distributed():
        return record
    gathered: list = [None] * world_size()
    dist.all_gather_object(gathered, record)
    out = dict(record)
    for key, value in record.items():
        if isinstance(value, float):
            values = [r[key] for r in gathered if isinstance(r.get(key), float)]
            out[key] = sum(values) / len(values)
    return out


def broadcast_(tensors: list[torch.Tensor]) -> None:
    """Overwrite ``tensors`` (in place, on this rank's device) with rank 0's values."""
    if is_distributed():
        for t in tensors:
            dist.broadcast(t.data, src=0)


def broadcast_object(obj: T) -> T:
    """Rank 0's ``obj`` (any picklable value) on every rank."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]
