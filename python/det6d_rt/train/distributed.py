"""Synchronised BatchNorm that also runs on CPU (gloo), for data-parallel training.

torch's :class:`~torch.nn.SyncBatchNorm` has CUDA kernels only. :class:`RowSyncBatchNorm` computes the
batch statistics of every process's rows together — per channel, the sums of x and x² and the row count
are summed over the processes by :class:`SumOverProcesses`, an all-reduce whose backward pass
all-reduces the gradient, so each process's share of the gradient flows through the shared statistics
as in SyncBatchNorm — then normalises locally. Sums are taken in float64 so E[x²] − E[x]² does not
lose the variance of features with a large mean. With the loss normalisers summed too
(:func:`det6d_rt.train.losses.compute_losses` ``reduce_count``), N processes with batch B compute the
gradient of one process with batch N·B (test: 2 gloo processes against one).

It is not a subclass of SyncBatchNorm (DistributedDataParallel refuses those off GPU); its
``takes_rows`` flag makes the model's channels-last rows path (``model.ragged.batch_norm_rows``) hand
it its (R, C) rows. It keeps the parameter and buffer names (``weight``, ``bias``,
``running_mean``, ``running_var``, ``num_batches_tracked``): checkpoints are unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["RowSyncBatchNorm", "SumOverProcesses", "convert_sync_batchnorm", "end_process_group",
           "summed_over_processes"]


def end_process_group() -> None:
    """End the default process group, if any: a barrier first, so no process closes its
    connections while another is still in a collective, then ``destroy_process_group`` — before
    the interpreter's exit tears the group (and rank 0's store server) down in whatever order.
    Call it on success only: after an error a barrier could wait for a process that is gone."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def summed_over_processes(t: torch.Tensor) -> torch.Tensor:
    """A copy of `t` summed over the processes of the default group (no autograd)."""
    import torch.distributed as dist

    y = t.clone(memory_format=torch.contiguous_format)
    dist.all_reduce(y)
    return y


class SumOverProcesses(torch.autograd.Function):
    """``y = Σ_processes x`` over the default group, differentiable: every process's ``y`` feeds its
    own loss, so ``dL/dx`` is the sum of all processes' ``dL/dy`` — another all-reduce.

    Ours rather than ``torch.distributed.nn.functional.all_reduce`` (deprecated): that one binds the
    default ProcessGroup as a default argument when first imported, so a group created before the
    import stays referenced after ``destroy_process_group()`` — with its store, whose server lives in
    rank 0 — until the interpreter tears it down at exit (test_train_loop checks none survives)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return summed_over_processes(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return summed_over_processes(grad)


class RowSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm over the rows of all processes of the default group (any device)."""

    # model.ragged.batch_norm_rows hands such a module its (R, C) rows (not the local statistics)
    takes_rows = True

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"x: expected (R, C) rows or (N, C, ...) input, got {tuple(x.shape)}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        self._check_input_dim(x)
        c = self.num_features
        if x.shape[1] != c:
            raise ValueError(f"x: expected {c} channels in dim 1, got {tuple(x.shape)}")
        if not (self.training and dist.is_available() and dist.is_initialized()
                and dist.get_world_size() > 1):
            return F.batch_norm(
                x, self.running_mean, self.running_var, self.weight, self.bias,
                self.training or not self.track_running_stats, self.momentum or 0.0, self.eps)
        rows = x if x.dim() == 2 else x.movedim(1, -1).reshape(-1, c)
        r64 = rows.double()
        packed = torch.cat([r64.sum(0), (r64 * r64).sum(0),
                            r64.new_tensor([float(rows.shape[0])])])
        packed = SumOverProcesses.apply(packed)
        n = packed[2 * c]
        mean = packed[:c] / n
        var = (packed[c:2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                f = (1.0 / float(self.num_batches_tracked) if self.momentum is None
                     else self.momentum)
                unbiased = var * (n / (n - 1)).clamp_min(0.0) if float(n) > 1 else var
                self.running_mean.mul_(1 - f).add_(mean.to(self.running_mean.dtype), alpha=f)
                self.running_var.mul_(1 - f).add_(unbiased.to(self.running_var.dtype), alpha=f)
        inv = torch.rsqrt(var + self.eps).to(rows.dtype)
        y = (rows - mean.to(rows.dtype)) * inv
        if self.affine:
            y = y * self.weight + self.bias
        if x.dim() == 2:
            return y
        return y.reshape(x.movedim(1, -1).shape).movedim(-1, 1)


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Every BatchNorm{1,2,3}d of `module` replaced (in place where nested) by a
    :class:`RowSyncBatchNorm` with the same parameters and statistics."""
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(
            module, RowSyncBatchNorm):
        out = RowSyncBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                               module.track_running_stats)
        if module.affine:
            with torch.no_grad():
                out.weight.copy_(module.weight)
                out.bias.copy_(module.bias)
        if module.track_running_stats:
            out.running_mean.copy_(module.running_mean)
            out.running_var.copy_(module.running_var)
            out.num_batches_tracked.copy_(module.num_batches_tracked)
        out.train(module.training)
        return out.to(module.running_mean.device if module.running_mean is not None else "cpu")
    for name, child in module.named_children():
        new = convert_sync_batchnorm(child)
        if new is not child:
            setattr(module, name, new)
    return module
