"""The training loop: data, model, targets and losses, optimiser, logs, checkpoints, resume, DDP.

One process trains on CPU or one CUDA device; ``torchrun --nproc_per_node=N -m det6d_rt.train …``
starts N of them (gloo on CPU, nccl on CUDA): each reads its share of every epoch's frame order
(:class:`EpochSampler`), gradients are averaged by DistributedDataParallel, and rank 0 alone writes the
log and the checkpoints.

Reproducibility: the frame order of epoch e is a permutation drawn from ``(seed, e)``, and the
augmentation of frame i in epoch e from ``(seed, e, i)`` (:class:`~det6d_rt.train.dataset.
KittiTrainDataset`), so neither depends on the number of loader workers. A checkpoint stores the
epoch and the iteration inside it; resuming skips the frames already seen in that epoch and restores
the optimiser, the schedule and the RNG states, so K iterations + resume + K iterations give the
losses of 2K uninterrupted iterations (tested on CPU).

Checkpoints (``RUN_DIR/checkpoints/``) are the OpenPCDet dict plus our resolved config
(:func:`det6d_rt.model.save_checkpoint`) and ``scheduler_state`` / ``rng_state`` / ``it_in_epoch`` /
``train_args``; written atomically (temp file + rename) every ``ckpt_every`` iterations, at each
epoch end and on Ctrl-C / SIGTERM. A non-finite loss or gradient stops the run with :class:`TrainingDiverged`
naming the iteration and the last good checkpoint; a non-finite state is never written.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import numpy as np
import torch

from .. import config as C
from .optim import OptimizationConfig, build_optimizer, build_scheduler

__all__ = ["TrainArgs", "TrainingDiverged", "EpochSampler", "Trainer", "train", "resolve_config"]


class TrainingDiverged(RuntimeError):
    """The loss or the gradient became non-finite."""


@dataclass
class TrainArgs:
    """What ``det6d-train`` takes (None = the config's OPTIMIZATION value)."""

    config: str
    data: str
    split: str = "train"
    val_split: Optional[str] = None
    epochs: Optional[int] = None
    batch_size: Optional[int] = None
    lr: Optional[float] = None
    workers: int = 0
    out: str = "runs/det6d"
    resume: Optional[str] = None
    eval_every: int = 0
    device: str = "cpu"
    amp: Optional[str] = None
    seed: int = 0
    ckpt_every: int = 500
    max_iters: Optional[int] = None
    skip_bad: bool = False
    gt_db: Optional[str] = None
    threads: Optional[int] = None
    log_every: int = 1
    progress: bool = True
    sync_bn: bool = False
    keep_checkpoints: int = 3


def resolve_config(name_or_path: str) -> C.Det6DConfig:
    """A shipped config name (``det6d_car``), a shipped file name or a yaml path."""
    s = str(name_or_path)
    stem = s[:-5] if s.endswith(".yaml") and os.sep not in s else s
    if stem in C.CONFIG_NAMES:
        return C.default_config(stem)
    if not Path(s).is_file():
        raise FileNotFoundError(
            f"CONFIG: expected a shipped name ({', '.join(C.CONFIG_NAMES)}) or a yaml file, "
            f"got {s!r} (no such file)")
    return C.from_yaml(s)


class EpochSampler(torch.utils.data.Sampler):
    """This rank's frame order for one epoch: a permutation from (seed, epoch), padded to a multiple
    of the world size by repeating its head (as DistributedSampler), rank r takes every world-th
    frame from r; ``set_start(k)`` skips the first k of them (resume inside an epoch)."""

    def __init__(self, n: int, seed: int = 0, rank: int = 0, world: int = 1, shuffle: bool = True):
        if n < 1:
            raise ValueError(f"n: expected a non-empty data set, got {n} frames")
        self.n, self.seed, self.rank, self.world, self.shuffle = n, int(seed), rank, world, shuffle
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def set_start(self, start: int) -> None:
        self.start = int(start)

    def order(self) -> List[int]:
        idx = (np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
               if self.shuffle else np.arange(self.n))
        per = math.ceil(self.n / self.world)
        idx = np.concatenate([idx, idx[: per * self.world - self.n]])
        return idx[self.rank::self.world].tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order()[self.start:])

    def __len__(self) -> int:
        return max(math.ceil(self.n / self.world) - self.start, 0)


def _seed_worker(worker_id: int) -> None:
    # Augmentation draws come from the dataset's own (seed, epoch, index) generators; this only keeps
    # stray global RNG use in a worker from depending on the process it forked from.
    s = torch.initial_seed() % 2 ** 32
    np.random.seed(s)
    random.seed(s)


def _finite_state(model: torch.nn.Module) -> Optional[str]:
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            return k
    return None


class Trainer:
    """Holds the run; :meth:`fit` trains. Built by :func:`train` from :class:`TrainArgs`."""

    def __init__(self, args: TrainArgs):
        from ..model import Det6DModel
        from . import losses, targets
        from .dataset import KittiTrainDataset, collate

        self.args = args
        self.cfg = resolve_config(args.config)
        self.optim_cfg = OptimizationConfig.from_config(self.cfg)
        # the group is ours to end (close) only when this Trainer started it
        self.rank, self.world, self.owns_group = _init_distributed(args.device)
        self.is_main = self.rank == 0
        if args.threads:
            torch.set_num_threads(int(args.threads))
            from .. import ops

            ops.set_num_threads(int(args.threads))  # the point ops and fused training kernels
        self.device = _device(args.device, self.rank)
        if args.amp not in (None, "bf16"):
            raise ValueError(f"--amp: expected bf16 (or nothing), got {args.amp!r}")
        self.out = Path(args.out)
        self.ckpt_dir = self.out / "checkpoints"
        if self.is_main:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        self.epochs = args.epochs or self.optim_cfg.num_epochs
        self.batch_size = args.batch_size or self.optim_cfg.batch_size_per_gpu
        self.lr = args.lr if args.lr is not None else self.optim_cfg.lr

        torch.manual_seed(args.seed)
        self.dataset = KittiTrainDataset(args.data, args.split, self.cfg, training=True,
                                         seed=args.seed, skip_bad=args.skip_bad,
                                         gt_db=args.gt_db)
        self.sampler = EpochSampler(len(self.dataset), args.seed, self.rank, self.world)
        self.collate = collate
        self.model = Det6DModel(self.cfg).to(self.device)
        self.net = self.model
        if self.world > 1:
            if args.sync_bn:
                # torch's SyncBatchNorm has CUDA kernels only; ours runs on gloo too
                if self.device.type == "cuda":
                    self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
                else:
                    from .distributed import convert_sync_batchnorm

                    self.model = convert_sync_batchnorm(self.model)
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.targets, self.losses = targets, losses
        # DDP: normalise by the counts of the whole global batch (see compute_losses)
        self.reduce_count = _mean_over_processes if self.world > 1 else None
        self.optimizer = build_optimizer(self.model, self.optim_cfg, self.lr)
        self.steps_per_epoch = math.ceil(len(self.sampler) / self.batch_size)
        self.total_steps = self.epochs * self.steps_per_epoch
        self.scheduler = build_scheduler(self.optimizer, self.optim_cfg, self.total_steps,
                                         self.steps_per_epoch, self.lr)
        self.epoch, self.it_in_epoch, self.it = 0, 0, 0
        self.last_checkpoint: Optional[Path] = None
        if args.resume:
            self._resume(args.resume)

    # -- checkpoints ------------------------------------------------------------------------------
    def _resume(self, path: str) -> None:
        from ..model.checkpoint import check_state_dict, read_checkpoint

        state, meta = read_checkpoint(path)
        to_load = dict(state)
        for k in check_state_dict(self.model, state, str(path)):  # tolerated: global_step only
            to_load[k] = self.model.state_dict()[k]
        self.model.load_state_dict(to_load, strict=True)
        opt = meta.get("optimizer_state")
        if isinstance(opt, dict) and opt.get("state") is not None:
            self.optimizer.load_state_dict(opt)
            sched = meta.get("scheduler_state")
            if isinstance(sched, dict):
                self.scheduler.load_state_dict(sched)
            self.epoch = int(meta.get("epoch", 0))
            self.it_in_epoch = int(meta.get("it_in_epoch", 0))
            self.it = int(meta.get("it", 0))
            rng = meta.get("rng_state")
            if isinstance(rng, dict):
                torch.set_rng_state(rng["torch"])
                name, key, pos, has_gauss, cached = rng["numpy"]
                np.random.set_state((name, np.asarray(key, dtype=np.uint32), pos, has_gauss,
                                     cached))
                random.setstate(_tuplify(rng["python"]))
        # else: a model-only checkpoint (e.g. a shipped zoo model): fresh optimiser and schedule
        self.last_checkpoint = Path(path)

    def save(self, tag: str) -> Optional[Path]:
        """Write a checkpoint (rank 0); refuses a non-finite model. Returns its path."""
        if not self.is_main:
            return None
        from ..model.checkpoint import save_checkpoint

        bad = _finite_state(self.model)
        if bad is not None:
            raise TrainingDiverged(
                f"iteration {self.it}: {bad} is not finite; checkpoint not written "
                f"(last good checkpoint: {self.last_checkpoint})")
        extra = {
            "scheduler_state": self.scheduler.state_dict(),
            "it_in_epoch": self.it_in_epoch,
            # plain ints / strings / tensors only: checkpoints are read with weights_only=True
            "rng_state": {"torch": torch.get_rng_state(), "numpy": _np_state(),
                          "python": random.getstate()},
            "train_args": dataclasses.asdict(self.args),
        }
        path = self.ckpt_dir / f"checkpoint_{tag}.pth"
        save_checkpoint(self.model, path, epoch=self.epoch, it=self.it,
                        optimizer_state=self.optimizer.state_dict(), extra=extra)
        latest = self.ckpt_dir / "latest.pth"
        tmp = latest.with_name("latest.pth.tmp")
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()
        try:
            os.link(path, tmp)  # a second name for the same bytes, no copy
        except OSError:
            shutil.copyfile(path, tmp)
        os.replace(tmp, latest)
        self.last_checkpoint = path
        self._prune()
        return path

    def _prune(self) -> None:
        its = sorted(self.ckpt_dir.glob("checkpoint_it*.pth"), key=lambda p: p.stat().st_mtime)
        for p in its[: max(len(its) - self.args.keep_checkpoints, 0)]:
            p.unlink()

    # -- one step -----------------------------------------------------------------------------------
    def step(self, batch: Dict[str, Any]) -> Dict[str, float]:
        dev = self.device
        dtype = next(self.model.parameters()).dtype  # float32; float64 in the DDP equality test
        points = torch.from_numpy(np.ascontiguousarray(batch["points"])).to(dev, dtype)
        gt_boxes = [torch.from_numpy(np.asarray(b, np.float32)).to(dev, dtype)
                    for b in batch["gt_boxes"]]
        gt_labels = [torch.from_numpy(np.asarray(b, np.int64)).to(dev) for b in batch["gt_labels"]]
        if self.args.amp == "bf16":
            with torch.autocast(device_type=dev.type, dtype=torch.bfloat16):
                out = self.net(points)
            out = {k: _to_float(v) for k, v in out.items()}
        else:
            out = self.net(points)
        tg = self.targets.assign_targets(out, gt_boxes, gt_labels, self.cfg)
        loss, terms = self.losses.compute_losses(out, tg, self.cfg,
                                                 reduce_count=self.reduce_count)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise TrainingDiverged(
                f"iteration {self.it}: loss is {value} ({_fmt_terms(terms)}); stopped, "
                f"nothing written (last good checkpoint: {self.last_checkpoint})")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.optim_cfg.grad_norm_clip)
        if not torch.isfinite(gn):
            raise TrainingDiverged(
                f"iteration {self.it}: gradient norm is {float(gn)}; stopped, nothing written "
                f"(last good checkpoint: {self.last_checkpoint})")
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        return {"loss": value, **{k: float(v) for k, v in terms.items()},
                "grad_norm": float(gn), "lr": float(lr)}

    # -- the run ------------------------------------------------------------------------------------
    def loader(self):
        self.sampler.set_epoch(self.epoch)
        self.sampler.set_start(self.it_in_epoch * self.batch_size)
        self.dataset.set_epoch(self.epoch)
        return torch.utils.data.DataLoader(
            self.dataset, batch_size=self.batch_size, sampler=self.sampler,
            collate_fn=self.collate, num_workers=self.args.workers,
            worker_init_fn=_seed_worker if self.args.workers else None,
            persistent_workers=False, drop_last=False)

    def fit(self) -> List[Dict[str, float]]:
        """Train to the last epoch (or ``max_iters``); returns this process's per-iteration log."""
        from .logging import Logger

        log = Logger(self.out, enabled=self.is_main, progress=self.args.progress,
                     total=self.total_steps, start=self.it)
        if self.is_main:
            log.event({"event": "start", "config": self.cfg.hash(), "frames": len(self.dataset),
                       "world_size": self.world, "batch_size": self.batch_size,
                       "steps_per_epoch": self.steps_per_epoch, "epochs": self.epochs,
                       "device": str(self.device), "amp": self.args.amp,
                       "resumed_from": str(self.args.resume) if self.args.resume else None})
        history: List[Dict[str, float]] = []
        self.model.train()
        restore = _terminate_as_interrupt()
        try:
            while self.epoch < self.epochs:
                t_load = time.perf_counter()
                for batch in self.loader():
                    t0 = time.perf_counter()
                    rec = self.step(batch)
                    t1 = time.perf_counter()
                    self.it += 1
                    self.it_in_epoch += 1
                    n = len(batch["frame_id"]) * self.world
                    rec.update(it=self.it, epoch=self.epoch, frames=n,
                               step_s=t1 - t0, load_s=t0 - t_load,
                               frames_per_s=n / max(t1 - t_load, 1e-9))
                    history.append(rec)
                    if self.it % max(self.args.log_every, 1) == 0:
                        log.iteration(rec)
                    if self.args.ckpt_every and self.it % self.args.ckpt_every == 0:
                        self.save(f"it{self.it}")
                    if self.args.max_iters and self.it >= self.args.max_iters:
                        self.save(f"it{self.it}")
                        return history
                    t_load = time.perf_counter()
                self.epoch += 1
                self.it_in_epoch = 0
                self.save(f"epoch{self.epoch}")
                if (self.args.eval_every and self.args.val_split
                        and self.epoch % self.args.eval_every == 0 and self.is_main):
                    from .evaluation import evaluate_split

                    res = evaluate_split(self.model, self.args.data, self.args.val_split, self.cfg)
                    log.event({"event": "eval", "epoch": self.epoch, "it": self.it, **res})
                    self.model.train()
        except KeyboardInterrupt:
            path = self.save(f"it{self.it}")
            log.event({"event": "interrupted", "it": self.it, "checkpoint": str(path)})
            raise
        finally:
            restore()
            log.close()
        return history

    def close(self) -> None:
        """End the process group this Trainer started (:func:`~.distributed.end_process_group`; a
        no-op otherwise, or called twice). Called by :func:`train` after a successful :meth:`fit`,
        not after an error. The Trainer cannot train after it."""
        from .distributed import end_process_group

        if self.owns_group:
            end_process_group()
            self.net = self.model  # DDP's reducer holds the group too
        self.owns_group = False


def _terminate_as_interrupt():
    """SIGTERM (``kill``, a batch scheduler's notice) and SIGINT — which a shell leaves ignored for
    background jobs — end the run like Ctrl-C: a checkpoint first. Main thread only; returns the
    function that puts the previous handlers back."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    return lambda: [signal.signal(sig, h) for sig, h in old.items()]


def _np_state():
    name, key, pos, has_gauss, cached = np.random.get_state()
    return [name, [int(k) for k in key], int(pos), int(has_gauss), float(cached)]


def _tuplify(x):
    return tuple(_tuplify(v) for v in x) if isinstance(x, (list, tuple)) else x


def _to_float(v):
    if torch.is_tensor(v) and v.is_floating_point():
        return v.float()
    if isinstance(v, list):
        return [_to_float(x) for x in v]
    return v


def _fmt_terms(terms: Dict[str, Any]) -> str:
    return ", ".join(f"{k} {float(v):.4g}" for k, v in terms.items())


def _mean_over_processes(t: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    from .distributed import summed_over_processes

    return summed_over_processes(t) / dist.get_world_size()


def _init_distributed(device: str):
    """(rank, world size, whether it started the group): initialises the process group when
    torchrun started several processes and nobody has yet."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, False
    import torch.distributed as dist

    started = not dist.is_initialized()
    if started:
        # torch.distributed.nn.functional binds `group.WORLD` as a default argument when first
        # imported, and DistributedDataParallel imports it (through torch._dynamo) after the group
        # exists: the group would then outlive destroy_process_group() (Trainer.close) and end only
        # in the interpreter's teardown. Imported first, it binds None (= the default group per call).
        import torch.distributed.nn.functional  # noqa: F401

        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), started


def _device(name: str, rank: int) -> torch.device:
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device: cuda requested but torch sees no CUDA device "
                             f"(torch {torch.__version__}); use --device cpu")
        local = int(os.environ.get("LOCAL_RANK", rank))
        torch.cuda.set_device(local)
        return torch.device("cuda", local)
    raise ValueError(f"--device: expected cpu or cuda, got {name!r}")


def train(args: TrainArgs) -> List[Dict[str, float]]:
    """Run a training (see :class:`TrainArgs`); returns the per-iteration log of this process.
    Under torchrun the process group it started is ended on success (:meth:`Trainer.close`)."""
    trainer = Trainer(args)
    history = trainer.fit()
    trainer.close()
    return history
