"""Training step of det6d_rt.model: ragged (default) vs padded grouping, fused vs torch kernels.

A full step per batch (forward with the point ops, the loss, backward, Adam step) in train mode,
timed per frame at batch 1 and 2 (and ``--batch-size B``), the two formulations interleaved step
by step on one model so that both see the same machine load and the same frames; successive steps
cycle through the sample frames (the ragged work depends on the scene: the distinct hits per group
vary 2.5x between them) and the figure is the mean over whole cycles. Also a per-phase split
(forward / loss / backward / optimiser step, the point ops inside the forward), the process CPU
time, and the peak RSS of a fresh process running each configuration on the first frames
(``VmHWM``; ``--no-rss`` skips it).

Input: real KITTI frames 000000.. of the shared samples, preprocessed (range crop, seeded sampling
to 16384); without them the built-in synthetic scene. Loss: ``det6d_rt.train.losses`` on
``det6d_rt.train.targets.assign_targets`` with the frames' Car labels when importable, else the sum
of squares of cls_logits + reg_codes + vote offsets + the SASA confidence logits (every parameter
gets a gradient); the printout says which. Weights: a fresh init (seed 0).

    PYTHONPATH=python python benchmarks/bench_train.py [--threads 2] [--cycles 1]
        [--batch-size 4] [--groupings ragged,padded] [--kernels fused,torch]
        [--device cpu|cuda] [--amp bf16] [--profile]

``--kernels fused,torch`` runs the ragged formulation twice per step, with the fused C++ kernels of
``det6d_rt.model.ragged`` (BatchNorm + ReLU, segment max, hoisted gather) and with the torch ops
they replace, interleaved like the groupings (configurations ``ragged/fused``, ``ragged/torch``);
``fused-dense`` is ``fused`` with the plain dense backward for the pooled last layers (the A/B of
``ragged.LinearBatchNormMax``).
``--profile`` adds one torch.profiler step per configuration after the timed ones: the time of
the BN + ReLU, segment-max, first-layer-gather and pooled-last-layer phases, forward and backward
(profiler overhead included; compare the configurations with each other, not with the step times).

Machines here are shared: compare the two formulations of the same run, and read the load average
and the CPU time printed with them (2 threads under load lose much of their time to OpenMP
waits: the CPU time then exceeds the wall time by far).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import KITTI, environment, print_table, write_json  # noqa: E402

N_FRAMES = 6  # 000000 .. 000005 of the shared samples


def load_frames(cfg, n: int):
    """n preprocessed frames (num_points, F) and their Car boxes (G, 9) LiDAR, labels (G,)."""
    from det6d_rt.data.synthetic import synthetic_scene
    from det6d_rt.preprocess import preprocess_for

    frames, boxes, source = [], [], "synthetic scene (det6d_rt.data.synthetic)"
    vel = KITTI / "training" / "velodyne"
    have_kitti = vel.is_dir() and all((vel / f"{i:06d}.bin").is_file() for i in range(N_FRAMES))
    for i in range(n):
        j = i % N_FRAMES
        if have_kitti:
            raw = np.fromfile(vel / f"{j:06d}.bin", dtype=np.float32).reshape(-1, 4)
            boxes.append(_kitti_cars(j))
            source = f"KITTI training {', '.join(f'{k:06d}' for k in range(min(n, N_FRAMES)))}" \
                     " (preprocessed, seed = frame number)"
        else:
            raw = synthetic_scene(seed=j)
            boxes.append(np.zeros((0, 9), np.float32))
        frames.append(preprocess_for(cfg, raw, seed=i).points)
    return frames, boxes, source


def _kitti_cars(j: int) -> np.ndarray:
    from det6d_rt.data.calib import Calibration
    from det6d_rt.data.kitti import anno_to_lidar_boxes, read_label

    lab = KITTI / "training" / "label_2" / f"{j:06d}.txt"
    cal = KITTI / "training" / "calib" / f"{j:06d}.txt"
    if not (lab.is_file() and cal.is_file()):
        return np.zeros((0, 9), np.float32)
    anno = read_label(lab)
    cars = np.asarray(anno["name"]) == "Car"
    if not cars.any():
        return np.zeros((0, 9), np.float32)
    sub = {k: (np.asarray(v)[cars] if np.ndim(v) else v) for k, v in anno.items()}
    return anno_to_lidar_boxes(sub, Calibration.from_file(cal)).astype(np.float32)


def make_loss(cfg):
    """(loss_fn(out, gt_boxes) → scalar, description)."""
    import torch

    try:
        from det6d_rt.train.losses import compute_losses
        from det6d_rt.train.targets import assign_targets
    except ImportError:
        def sum_of_squares(out, gt):
            terms = [out["cls_logits"], out["reg_codes"], out["vote_offsets"]]
            terms += [c for c in out["sa_conf_logits"] if c is not None]
            return sum((t.float() ** 2).sum() for t in terms)
        return sum_of_squares, ("sum of squares of cls_logits, reg_codes, vote offsets, SASA "
                                "logits (det6d_rt.train.losses not importable)")

    def official(out, gt):
        dev = out["vote_xyz"].device
        boxes = [torch.from_numpy(g).to(dev) for g in gt]
        labels = [torch.ones(len(g), dtype=torch.long, device=dev) for g in gt]
        with torch.no_grad():
            targets = assign_targets(out, boxes, labels, cfg)
        return compute_losses(out, targets, cfg)[0]
    return official, "det6d_rt.train.losses.compute_losses on assign_targets (KITTI Car labels)"


_OPS_MS = [0.0]  # point-op time of the current step (the wrapped det6d_rt.model.point_ops calls)


def _wrap_point_ops() -> None:
    from det6d_rt.model import detector as det_mod
    from det6d_rt.model import point_ops

    if getattr(det_mod.point_ops, "_bench_wrapped", False):
        return
    for name in ("furthest_point_sample", "weighted_furthest_point_sample",
                 "feature_furthest_point_sample", "ball_query"):
        fn = getattr(point_ops, name)

        def wrapped(*a, _fn=fn, **k):
            t0 = time.perf_counter()
            r = _fn(*a, **k)
            _OPS_MS[0] += (time.perf_counter() - t0) * 1e3
            return r
        setattr(point_ops, name, wrapped)
    point_ops._bench_wrapped = True


class Stepper:
    """One model + Adam; ``step(config)`` runs a full training step and records its phases."""

    def __init__(self, cfg, batch: int, device: str, amp: str, threads: int):
        import torch

        from det6d_rt.model import build_model

        self.torch = torch
        torch.manual_seed(0)
        self.model = build_model(cfg).to(device).train()
        self.opt = torch.optim.Adam(self.model.parameters(), lr=1e-4)
        # all sample frames: the ragged work depends on the scene (distinct hits per group vary
        # 2.5x between these frames), so successive steps cycle through them
        frames, self.gt_all, self.source = load_frames(cfg, max(N_FRAMES, batch))
        self.all_points = [torch.from_numpy(f).to(device) for f in frames]
        self.cursor = 0
        self.loss_fn, self.loss_name = make_loss(cfg)
        self.device, self.amp, self.batch = device, amp, batch
        self.phases = defaultdict(lambda: defaultdict(list))
        _wrap_point_ops()

    def advance(self) -> None:
        """Next batch of frames (every formulation of a repeat sees the same frames)."""
        self.cursor = (self.cursor + self.batch) % len(self.all_points)

    def _sync(self):
        if self.device.startswith("cuda"):
            self.torch.cuda.synchronize()

    def step(self, config: str) -> float:
        """config: a grouping, or "ragged/fused" | "ragged/torch" (the kernels of model.ragged)."""
        from det6d_rt.model import ragged

        grouping, _, kern = config.partition("/")
        self.model.grouping = grouping
        pooled = ragged.linear_bn_max
        if kern == "fused-dense":  # the plain backward for the pooled last layers
            ragged.linear_bn_max = lambda *a, **k: None
        try:
            with ragged.use_kernels("fused" if kern in ("", "fused-dense") else kern):
                return self._step(config)
        finally:
            ragged.linear_bn_max = pooled

    def _step(self, config: str) -> float:
        torch = self.torch
        n = len(self.all_points)
        sel = [(self.cursor + i) % n for i in range(self.batch)]
        points = torch.stack([self.all_points[i] for i in sel])
        gt = [self.gt_all[i] for i in sel]
        _OPS_MS[0] = 0.0
        self._sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        ctx = (torch.autocast(device_type=self.device.split(":")[0], dtype=torch.bfloat16)
               if self.amp == "bf16" else torch.autocast(self.device.split(":")[0], enabled=False))
        with ctx:
            out = self.model(points)
            self._sync()
            t1 = time.perf_counter()
            loss = self.loss_fn(out, gt)
        self._sync()
        t2 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self._sync()
        t3 = time.perf_counter()
        self.opt.step()
        self._sync()
        t4 = time.perf_counter()
        ph_cpu = (time.process_time() - c0) * 1e3
        if not torch.isfinite(loss):
            raise SystemExit(f"{config}: non-finite loss {float(loss)}")
        ph = self.phases[config]
        for k, v in (("forward", t1 - t0), ("loss", t2 - t1), ("backward", t3 - t2),
                     ("optimiser step", t4 - t3), ("step", t4 - t0)):
            ph[k].append(v * 1e3)
        ph["  point ops (in forward)"].append(_OPS_MS[0])
        ph["cpu"].append(ph_cpu)  # process CPU time (all threads): spin-waits under load show here
        return (t4 - t0) * 1e3


def vm_hwm_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def rss_child(args) -> None:
    """Child mode: 2 steps of one configuration, then print the process's peak RSS as json."""
    if args.malloc == "retain":
        from det6d_rt._process import retain_malloc

        retain_malloc()
    cfg, _ = _setup(args)
    st = Stepper(cfg, args.rss_batch, args.device, args.amp, args.threads)
    for _ in range(2):
        st.step(args.rss_grouping)  # a configuration: grouping[/kernels]
    print(json.dumps({"peak_rss_mb": vm_hwm_mb()}))


def _setup(args):
    import torch

    from det6d_rt import config as C

    torch.set_num_threads(args.threads)
    try:
        from det6d_rt import ops

        ops.set_num_threads(args.threads)
        simd = "fused mlp fast path" if ops.mlp_max_has_fast_path() else "no fused fast path"
    except ImportError:
        simd = "no compiled ops"
    return C.default_config(args.config), simd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=1,
                    help="timed passes over the sample frames per configuration (batch b: "
                         "ceil(6 / b) steps per pass)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=None, help="also time this batch size")
    ap.add_argument("--groupings", default="ragged,padded")
    ap.add_argument("--kernels", default="fused",
                    help="kernels of the ragged formulation, comma-separated: fused (C++, the "
                         "default), fused-dense (fused, but the pooled last layers' backward "
                         "dense) and/or torch (the torch ops); several: compared step by step")
    ap.add_argument("--profile", action="store_true",
                    help="one profiled step per configuration: BN+ReLU / segment max / gather / "
                         "pooled last layer phase times, forward and backward")
    ap.add_argument("--config", default="det6d_car")
    ap.add_argument("--device", default="cpu", help="cpu | cuda[:i]")
    ap.add_argument("--amp", default="none", choices=["none", "bf16"])
    ap.add_argument("--no-rss", action="store_true", help="skip the per-configuration RSS runs")
    ap.add_argument("--omp-wait", default="env", choices=["env", "passive", "active"],
                    help="OMP_WAIT_POLICY for torch's OpenMP threads, set before torch loads "
                         "(env: as the environment has it). On a loaded machine the default "
                         "spinning threads lose most of the time waiting for each other "
                         "(measured here at load 5, 2 threads: 3-14 s per dense-frame step "
                         "spinning, 1.9-2.9 s passive)")
    ap.add_argument("--malloc", default="retain", choices=["retain", "default"],
                    help="retain: glibc keeps freed memory (fewer page faults; see retain_malloc)")
    ap.add_argument("--rss-grouping", help=argparse.SUPPRESS)
    ap.add_argument("--rss-batch", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.omp_wait != "env":
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait.upper()  # read when libgomp loads
    if args.rss_grouping:
        rss_child(args)
        return

    from det6d_rt._process import retain_malloc

    malloc = retain_malloc() if args.malloc == "retain" else "default glibc malloc settings"

    import torch

    cfg, simd = _setup(args)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: torch.cuda.is_available() is False")
    kerns = [k for k in args.kernels.split(",") if k]
    bad = [k for k in kerns if k not in ("fused", "fused-dense", "torch")]
    if bad or not kerns:
        raise SystemExit(f"--kernels: expected fused, fused-dense and/or torch, got "
                         f"{args.kernels!r}")
    groupings = []
    for g in (g for g in args.groupings.split(",") if g):
        groupings += [f"{g}/{k}" for k in kerns] if g == "ragged" and len(kerns) > 1 else (
            [f"{g}/{kerns[0]}"] if g == "ragged" else [g])
    batches = sorted({1, 2} | ({args.batch_size} if args.batch_size else set()))
    env = environment()
    dev_name = (torch.cuda.get_device_name(torch.device(args.device))
                if args.device.startswith("cuda") else env.get("cpu", "?"))
    print(f"CPU: {env.get('cpu', '?')}, torch {torch.__version__} CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()} ({simd}), {args.threads} threads "
          f"(OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}); "
          f"device {args.device} ({dev_name}), amp {args.amp}; load average "
          f"{os.getloadavg()[0]:.2f} (other processes share these cores)")

    rows, results = [], {}
    for b in batches:
        st = Stepper(cfg, b, args.device, args.amp, args.threads)
        if b == batches[0]:
            print(f"input: {st.source}; loss: {st.loss_name}; allocator: {malloc}")
        for _ in range(args.warmup):
            for g in groupings:
                st.step(g)
        st.phases.clear()
        st.cursor = 0
        repeats = args.cycles * -(-N_FRAMES // b)  # every sample frame `cycles` times
        for _ in range(repeats):  # interleaved: both formulations see the same load and frames
            for g in groupings:
                st.step(g)
            st.advance()
        for g in groupings:
            ph = st.phases[g]
            # the mean over a whole pass of the sample frames is the throughput figure (a median
            # would pick one scene); medians are kept in the json
            med = {k: float(np.mean(v)) for k, v in ph.items()}
            rss = None
            if not args.no_rss:
                rss = _child_rss(args, g, b)
            results[f"{g}_b{b}"] = {"batch": b, "grouping": g, "mean_ms": med,
                                    "median_ms": {k: float(np.median(v)) for k, v in ph.items()},
                                    "samples_ms": {k: list(v) for k, v in ph.items()},
                                    "peak_rss_mb": rss}
            rows.append({"config": g, "batch": b, "step s/frame": med["step"] / b / 1e3,
                         "cpu s/frame": med["cpu"] / b / 1e3,
                         "forward": med["forward"] / b / 1e3,
                         "point ops": med["  point ops (in forward)"] / b / 1e3,
                         "loss": med["loss"] / b / 1e3, "backward": med["backward"] / b / 1e3,
                         "opt step": med["optimiser step"] / b / 1e3,
                         "frames/s": b * 1e3 / med["step"], "peak RSS MB": rss,
                         "n": len(ph["step"])})
        del st
    print(f"per frame, seconds (means over the interleaved steps, every sample frame once per "
          f"cycle); load average now {os.getloadavg()[0]:.2f}:")
    print_table(rows, ["config", "batch", "step s/frame", "cpu s/frame", "forward", "point ops",
                       "loss", "backward", "opt step", "frames/s", "peak RSS MB", "n"])
    for b in batches:
        fused = results.get(f"ragged/fused_b{b}")
        for other in ("ragged/fused-dense", "ragged/torch", "padded"):
            o = results.get(f"{other}_b{b}")
            if fused and o:
                print(f"batch {b}: {other} / ragged/fused step time = "
                      f"{o['mean_ms']['step'] / fused['mean_ms']['step']:.2f}x "
                      f"(per-step ratios: median {np.median(_ratios(o, fused)):.2f}x)")
    if args.profile:
        prof = {g: profile_phases(cfg, max(batches), args, g) for g in groupings}
        results["profile"] = prof
        print(f"one profiled step per configuration, batch {max(batches)}, ms per step "
              f"(forward: the ragged functions' wall time incl. their torch ops; backward: their "
              f"autograd nodes; load average {os.getloadavg()[0]:.2f}):")
        print_table([{"config": g, **v} for g, v in prof.items()],
                    ["config"] + list(next(iter(prof.values()))))
    path = write_json(f"bench_train_{args.device.split(':')[0]}_{args.amp}", {
        "threads": args.threads, "device": args.device, "device_name": dev_name, "amp": args.amp,
        "torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "config": args.config, "malloc": malloc, "load_average_end": os.getloadavg()[0], "results": results})
    print(f"wrote {path}")


def _ratios(a: dict, b: dict) -> list:
    """Per-step ratios a / b of two interleaved configurations (same frames, same moment)."""
    return [x / y for x, y in zip(a["samples_ms"]["step"], b["samples_ms"]["step"])]


# autograd nodes of the phases: the torch ops (ReluBackward0 includes the few ReLUs outside the
# grouped MLPs) and the fused kernels' Functions
_BACKWARD_NODES = {
    "BN+ReLU": ("NativeBatchNormBackward0", "ReluBackward0", "ThresholdBackward0",
                "BatchNormRowsBackward"),
    "segment max": ("SegmentMaxBackward", "SegmentMaxFusedBackward"),
    "gather": ("IndexSelectBackward0", "HoistedGatherBackward"),
    "pooled layer": ("LinearBatchNormMaxBackward",),
}


def profile_phases(cfg, batch: int, args, config: str) -> dict:
    """One step of `config` under torch.profiler: ms of the BN+ReLU, segment-max and gather
    phases (forward: record_function around model.ragged's batch_norm_rows / segment_max /
    hoisted_gather; backward: the phase's autograd nodes) and of the whole step."""
    from torch.profiler import ProfilerActivity, profile, record_function

    from det6d_rt.model import ragged

    wrapped = {}
    for name, label in (("batch_norm_rows", "BN+ReLU"), ("segment_max", "segment max"),
                        ("hoisted_gather", "gather"), ("linear_bn_max", "pooled layer")):
        fn = getattr(ragged, name)
        wrapped[name] = fn

        def timed(*a, _fn=fn, _label=label, **k):
            with record_function(f"bench::{_label}"):
                return _fn(*a, **k)
        setattr(ragged, name, timed)
    try:
        st = Stepper(cfg, batch, args.device, args.amp, args.threads)
        st.step(config)  # warm-up
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            st.step(config)
            total = (time.perf_counter() - t0) * 1e3
    finally:
        for name, fn in wrapped.items():
            setattr(ragged, name, fn)
    ev = {e.key: e.cpu_time_total / 1e3 for e in prof.key_averages()}
    out = {"step (profiled)": total}
    for label, nodes in _BACKWARD_NODES.items():
        out[f"{label} fwd"] = ev.get(f"bench::{label}", 0.0)
        out[f"{label} bwd"] = sum(ev.get(f"autograd::engine::evaluate_function: {n}", 0.0)
                                  for n in nodes)
    return out


def _child_rss(args, grouping: str, batch: int):
    cmd = [sys.executable, __file__, "--rss-grouping", grouping, "--rss-batch", str(batch),
           "--threads", str(args.threads), "--config", args.config, "--device", args.device,
           "--amp", args.amp, "--malloc", args.malloc, "--omp-wait", args.omp_wait]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        print(f"RSS run {grouping} batch {batch} failed:\n{res.stderr[-2000:]}")
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])["peak_rss_mb"]


if __name__ == "__main__":
    main()
