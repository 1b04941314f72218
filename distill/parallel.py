"""FSDP2 for training the whole model (distributed.strategy=fsdp): `fully_shard` per transformer block, then the
root, and checkpoints as full state dicts in the unsharded layout (the one DDP and one process write), so a
checkpoint written under either strategy loads into the other, into an unsharded model, or under another process
count. Works on the CPU with gloo (what the tests run) and on CUDA with NCCL."""
from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor, nn


def shard(model: nn.Module, device: torch.device, bf16: bool) -> int:
    """Shard `model` in place over every process of the default group: each model.layers.Block (the aggregator's
    frame and global blocks, DINO's, the camera head's trunk) is its own FSDP unit, the root holds the rest
    (heads, embeddings, tokens). Returns the number of block units.

    bf16 (amp on CUDA): the aggregator's blocks gather their parameters in bf16 and reduce gradients in fp32;
    their inputs are not cast (autocast decides, as without FSDP), so the residual stream keeps the dtype it has
    unsharded. Everything else (heads, which run with autocast off) gathers in fp32. Gradient checkpointing
    composes: the recomputation in backward gathers a block's parameters again."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    from model.layers import Block

    mesh = init_device_mesh(device.type, (dist.get_world_size(),))
    low = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32, cast_forward_inputs=False)
    full = MixedPrecisionPolicy()
    aggregator = getattr(model, "aggregator", None)
    in_aggregator = {id(m) for m in aggregator.modules()} if aggregator is not None else set()
    units = 0
    for module in list(model.modules()):
        if isinstance(module, Block):
            fully_shard(module, mesh=mesh, mp_policy=low if bf16 and id(module) in in_aggregator else full)
            units += 1
    fully_shard(model, mesh=mesh, mp_policy=full)
    return units


def is_sharded(model: nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule
    return isinstance(model, FSDPModule)


def full_norm(norm: Tensor) -> Tensor:
    """clip_grad_norm_'s total over sharded gradients (a replicated DTensor) as a plain tensor."""
    return norm.full_tensor() if hasattr(norm, "full_tensor") else norm


def _names(model: nn.Module, optimizer: torch.optim.Optimizer) -> list[str]:
    """The optimizer's parameters by name, in the order optimizer.state_dict() numbers them."""
    name_of = {id(p): n for n, p in model.named_parameters()}
    return [name_of[id(p)] for g in optimizer.param_groups for p in g["params"]]


def full_state(model: nn.Module, optimizer: torch.optim.Optimizer | None = None) -> tuple[dict | None, dict | None]:
    """(model state dict, optimizer state dict or None without `optimizer`) of a sharded model, gathered onto
    rank 0's CPU in the layout an unsharded model's state_dict() and optimizer.state_dict() have (parameters
    numbered, not named); (None, None) on the other ranks. A collective: every rank calls it."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    model_sd = get_model_state_dict(model, options=options)
    optim_sd = get_optimizer_state_dict(model, optimizer, options=options) if optimizer is not None else None
    if dist.get_rank() != 0:
        return None, None
    if optimizer is None:
        return model_sd, None
    index = {n: i for i, n in enumerate(_names(model, optimizer))}
    optim_sd = {"state": {index[n]: v for n, v in optim_sd["state"].items()},
                "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in optim_sd["param_groups"]]}
    return model_sd, optim_sd


def load_full_state(model: nn.Module, optimizer: torch.optim.Optimizer, model_sd: dict, optim_sd: dict) -> None:
    """Load full (unsharded-layout) state dicts, read by every rank, into a sharded model and its optimizer: each
    rank keeps its shard. Parameters without optimizer state (never given a gradient) stay without it."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict, set_optimizer_state_dict

    names = _names(model, optimizer)
    named = {"state": {names[int(i)]: v for i, v in optim_sd["state"].items()},
             "param_groups": [{**g, "params": [names[int(i)] for i in g["params"]]} for g in optim_sd["param_groups"]]}
    set_model_state_dict(model, model_sd, options=StateDictOptions(full_state_dict=True))
    set_optimizer_state_dict(model, optimizer, named, options=StateDictOptions(full_state_dict=True, strict=False))


__all__ = ["shard", "is_sharded", "full_norm", "full_state", "load_full_state"]
