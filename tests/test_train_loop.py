"""det6d-train: sampler, schedule, a smoke run through export and the runtime, exact resume, the NaN
stop, the plot, bad data, and 2-process DDP equality.

The runs use a reduced Det6D config (4096 points, SA layers 1024 / 256+256 / 128+128, the official
widths and box code) on four simulated frames, so a training iteration takes a fraction of a second.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open3d")  # the simulator writes the training frames

from helpers import child_env  # noqa: E402

from det6d_rt import config as C  # noqa: E402
from det6d_rt.train import EpochSampler, OptimizationConfig  # noqa: E402
from det6d_rt.train.optim import build_optimizer, build_scheduler  # noqa: E402


def small_config_dict(num_points: int = 4096) -> dict:
    d = copy.deepcopy(C.default_config("det6d_car").to_dict())
    sa = d["MODEL"]["BACKBONE_3D"]["SA_CONFIG"]
    sa["NPOINT_LIST"] = [[1024], [256, 256], [128, 128]]
    sa["SAMPLE_RANGE_LIST"] = [[[0, num_points]], [[0, 1024], [0, 1024]], [[0, 256], [256, 512]]]
    d["MODEL"]["POINT_HEAD"]["SAMPLE_RANGE"] = [0, 128]
    for p in d["DATA_CONFIG"]["DATA_PROCESSOR"]:
        if p["NAME"] == "sample_points":
            p["NUM_POINTS"] = {"train": num_points, "test": num_points}
    # the simulator's calibration is KITTI's, but keep every point: more signal for 4 frames
    d["DATA_CONFIG"]["FOV_POINTS_ONLY"] = False
    return d


@pytest.fixture(scope="module")
def small_yaml(tmp_path_factory) -> Path:
    import yaml

    p = tmp_path_factory.mktemp("cfg") / "small.yaml"
    p.write_text(yaml.safe_dump(small_config_dict(), sort_keys=False))
    C.from_yaml(p)  # valid
    return p


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory) -> Path:
    from det6d_rt.sim.cli import generate

    out = tmp_path_factory.mktemp("sim")
    generate(out, frames=4, seed=11, terrain="mixed", progress=False)
    return out


def _args(small_yaml, sim_data, out, **kw):
    from det6d_rt.train import TrainArgs

    base = dict(config=str(small_yaml), data=str(sim_data), split="all", out=str(out), epochs=2,
                batch_size=2, workers=0, seed=3, ckpt_every=0, progress=False, threads=2)
    base.update(kw)
    return TrainArgs(**base)


# -- pieces ----------------------------------------------------------------------------------------
def test_epoch_sampler_order_ranks_and_start():
    s = EpochSampler(10, seed=5)
    s.set_epoch(0)
    a = list(s)
    assert sorted(a) == list(range(10))
    s.set_epoch(1)
    assert list(s) != a and sorted(s) == list(range(10))
    s.set_epoch(0)
    assert list(s) == a  # the order is a function of (seed, epoch) only
    s.set_start(4)
    assert list(s) == a[4:] and len(s) == 6
    r0, r1, r2 = (EpochSampler(10, seed=5, rank=r, world=3) for r in range(3))
    parts = [list(r) for r in (r0, r1, r2)]
    assert [len(p) for p in parts] == [4, 4, 4]  # padded to 12 by repeating the head
    assert sorted(parts[0] + parts[1] + parts[2]) == sorted(a + a[:2])
    with pytest.raises(ValueError, match="n: expected a non-empty"):
        EpochSampler(0)


def test_optimization_errors_name_the_key():
    with pytest.raises(C.ConfigError, match=r"OPTIMIZATION\.PCT_START: expected a number in \(0, 1\)"):
        OptimizationConfig.from_dict({"PCT_START": 1.5})
    with pytest.raises(C.ConfigError, match=r"OPTIMIZATION\.OPTIMIZER: expected one of"):
        OptimizationConfig.from_dict({"OPTIMIZER": "sgd_magic"})
    with pytest.raises(C.ConfigError, match=r"OPTIMIZATION\.LRR: unknown key"):
        OptimizationConfig.from_dict({"LRR": 1})
    with pytest.raises(C.ConfigError, match=r"OPTIMIZATION\.MOMS: expected 2 values"):
        OptimizationConfig.from_dict({"MOMS": [0.9]})


def test_one_cycle_follows_the_openpcdet_phases():
    """lr and β₁ per step against the one-cycle formulas written out by hand."""
    o = OptimizationConfig.from_dict({"LR": 0.01, "DIV_FACTOR": 10, "PCT_START": 0.4,
                                      "MOMS": [0.95, 0.85]})
    model = torch.nn.Linear(3, 2)
    opt = build_optimizer(model, o)
    total = 50
    sched = build_scheduler(opt, o, total, steps_per_epoch=10)

    def cos(a, b, t):  # cosine from a (t=0) to b (t=1)
        return b + (a - b) * (1 + math.cos(math.pi * t)) / 2

    up = 0.4 * total - 1  # torch counts phase ends as step indices
    for step in range(total):
        lr, beta1 = opt.param_groups[0]["lr"], opt.param_groups[0]["betas"][0]
        if step <= up:
            want_lr, want_b = cos(0.001, 0.01, step / up), cos(0.95, 0.85, step / up)
        else:
            t = (step - up) / (total - 1 - up)
            want_lr, want_b = cos(0.01, 0.001 / 1e4, t), cos(0.85, 0.95, t)
        assert lr == pytest.approx(want_lr, rel=1e-9, abs=1e-15), step
        assert beta1 == pytest.approx(want_b, rel=1e-9), step
        opt.step()
        sched.step()


# -- runs --------------------------------------------------------------------------------------------
def test_smoke_run_loss_falls_and_exports(small_yaml, sim_data, tmp_path):
    """20 iterations on the same 4 frames: the loss falls, the log has every term, the checkpoint
    goes through det6d-export and the torch-free Detector."""
    from det6d_rt.train import train
    from det6d_rt.train.logging import read_log

    out = tmp_path / "run"
    hist = train(_args(small_yaml, sim_data, out, epochs=10, max_iters=20, lr=0.003))
    losses = [h["loss"] for h in hist]
    assert len(losses) == 20 and all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses
    recs = [r for r in read_log(out) if "event" not in r]
    assert len(recs) == 20
    assert {"loss", "lr", "grad_norm", "frames_per_s", "step_s"} <= set(recs[0])
    assert len([k for k in recs[0] if k.startswith(("loss_", "point_", "vote", "sasa"))]) >= 4, \
        sorted(recs[0])
    ckpt = out / "checkpoints" / "latest.pth"
    assert ckpt.is_file()

    from det6d_rt.model import load_model

    model, rep = load_model(ckpt, return_report=True)
    assert rep.config_source == "embedded" and rep.meta["it"] == 20

    art = tmp_path / "model.det6d"
    r = subprocess.run([sys.executable, "-m", "det6d_export", str(ckpt), "-o", str(art)],
                       capture_output=True, text=True, env=child_env(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    import det6d_rt
    from det6d_rt.data.kitti import read_velodyne

    det = det6d_rt.Detector(str(art), num_threads=2)
    res = det.run(read_velodyne(sim_data / "velodyne" / "000000.bin"))
    assert np.isfinite(res.boxes).all() and res.boxes.shape[1] == 9


def test_resume_equals_uninterrupted(small_yaml, sim_data, tmp_path):
    """3 iterations + resume + 3 iterations = 6 uninterrupted iterations, loss for loss (CPU),
    across an epoch boundary (2 steps per epoch)."""
    from det6d_rt.train import train

    full = train(_args(small_yaml, sim_data, tmp_path / "full", epochs=4, max_iters=6))
    first = train(_args(small_yaml, sim_data, tmp_path / "a", epochs=4, max_iters=3))
    ckpt = tmp_path / "a" / "checkpoints" / "latest.pth"
    second = train(_args(small_yaml, sim_data, tmp_path / "a", epochs=4, max_iters=6,
                         resume=str(ckpt)))
    got = [h["loss"] for h in first + second]
    want = [h["loss"] for h in full]
    assert len(got) == 6
    assert got == want, (got, want)
    assert [h["lr"] for h in first + second] == [h["lr"] for h in full]


def test_nan_loss_stops_naming_iteration_and_checkpoint(small_yaml, sim_data, tmp_path,
                                                        monkeypatch):
    from det6d_rt.train import TrainingDiverged, train
    from det6d_rt.train import losses as L

    real = L.compute_losses
    calls = {"n": 0}

    def poisoned(out, tg, cfg, **kw):
        loss, terms = real(out, tg, cfg, **kw)
        calls["n"] += 1
        return (loss * float("nan"), terms) if calls["n"] == 3 else (loss, terms)

    monkeypatch.setattr(L, "compute_losses", poisoned)
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"iteration 2: loss is nan.*last good checkpoint: "
                                               r".*checkpoint_epoch1\.pth"):
        train(_args(small_yaml, sim_data, out, epochs=3))
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert names == ["checkpoint_epoch1.pth", "latest.pth"], names


def test_eval_plot_and_cli_errors(small_yaml, sim_data, tmp_path):
    from det6d_rt.train import train
    from det6d_rt.train.cli import main

    from det6d_rt.train.logging import read_log

    out = tmp_path / "run"
    train(_args(small_yaml, sim_data, out, epochs=1, val_split="all", eval_every=1))
    evals = [r for r in read_log(out) if r.get("event") == "eval"]
    assert len(evals) == 1 and evals[0]["frames"] == 4 and evals[0]["epoch"] == 1
    for k in ("Car_3d_R40_moderate", "Car_bev_R40_easy", "Car_RODS_R40", "Car_AOS"):
        assert 0.0 <= evals[0][k] <= 100.0, (k, evals[0])
    assert main(["--plot", str(out)]) == 0
    assert (out / "curves.png").stat().st_size > 1000
    assert main(["--plot", str(tmp_path / "nothing")]) == 2
    assert main(["no_such_config", "--data", str(sim_data)]) == 2
    assert main([str(small_yaml), "--data", str(sim_data), "--split", "nosplit",
                 "--out", str(tmp_path / "x")]) == 2


_DDP_CHILD = r"""
import json, os, sys
import torch
from det6d_rt.train import TrainArgs, Trainer
# float64: in float32 the tiny differences of the BN statistics computed in one process or in two
# move some segment-max arg-maxes, and Adam turns those gradients into full-size steps; in float64 the
# two runs agree to ~1e-13 in the gradient, so any real difference (a normaliser, the BN sync) shows.
torch.set_default_dtype(torch.float64)
args = TrainArgs(**json.loads(sys.argv[1]))
tr = Trainer(args)
if tr.rank == 0 and len(sys.argv) > 3:
    torch.save({k: v.detach().clone() for k, v in tr.model.state_dict().items()}, sys.argv[3])
tr.fit()
if tr.rank == 0:
    torch.save({k: v.detach().clone() for k, v in tr.model.state_dict().items()}, sys.argv[2])
import torch.distributed as dist
# WORLD_SIZE=2 and no group yet: the Trainer started it (and none in the 1-process run)
assert tr.owns_group == (tr.world > 1) == dist.is_initialized()
if tr.world > 1:
    import gc, weakref
    group = weakref.ref(dist.group.WORLD)
tr.close()  # what train() does after fit: the group it started ends before the interpreter does
assert not dist.is_initialized()
if tr.world > 1:
    gc.collect()
    assert group() is None, "the default ProcessGroup outlived Trainer.close()"
"""


def test_ddp_two_processes_equal_one_with_the_global_batch(small_yaml, sim_data, tmp_path):
    """2 gloo processes × batch 1 for K steps = 1 process × batch 2 (BN statistics synchronised
    across the processes), parameters equal to float tolerance."""
    import socket

    # one step: it runs the gradient all-reduce, the synchronised BN statistics and their running
    # averages, and the parameters agree to ~2e-10. From the third step on the runs part on the
    # Xeon (AVX-512 MKL): the float64 products of one batch of 2 and of two batches of 1 round
    # differently, Adam's first steps magnify the components with |g| ~ eps, and a sampled point
    # or arg-max flips (running_var off by 0.5 at step 3) — chaos, not a DDP difference.
    k = 1
    base = dict(config=str(small_yaml), data=str(sim_data), split="all", epochs=4, workers=0,
                seed=3, ckpt_every=0, progress=False, threads=1, max_iters=k, sync_bn=True)
    script = tmp_path / "child.py"
    script.write_text(_DDP_CHILD)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for rank in range(2):
        env = child_env(WORLD_SIZE=2, RANK=rank, LOCAL_RANK=rank, MASTER_ADDR="127.0.0.1",
                        MASTER_PORT=port, OMP_NUM_THREADS=1)
        a = dict(base, batch_size=1, out=str(tmp_path / "ddp"))
        procs.append(subprocess.Popen(
            [sys.executable, str(script), json.dumps(a), str(tmp_path / "ddp.pt")], env=env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(outs)
    one = dict(base, batch_size=2, out=str(tmp_path / "one"))
    r = subprocess.run([sys.executable, str(script), json.dumps(one), str(tmp_path / "one.pt"),
                        str(tmp_path / "init.pt")],
                       env=child_env(OMP_NUM_THREADS=1), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    a, b = torch.load(tmp_path / "ddp.pt"), torch.load(tmp_path / "one.pt")
    assert a.keys() == b.keys()
    assert all(a[n].dtype == torch.float64 for n in a if a[n].is_floating_point())
    worst = max((float((a[n] - b[n]).abs().max()), n) for n in a if a[n].is_floating_point())
    assert worst[0] < 1e-7, worst
    # and the step did move the weights (an Adam step at the one-cycle start: ~LR/10)
    init = torch.load(tmp_path / "init.pt")
    moved = max(float((b[n] - init[n]).abs().max()) for n in b if b[n].is_floating_point())
    assert moved > 1e-4, moved


_SBN_CHILD = r"""
import gc, os, sys, weakref, torch, torch.distributed as dist
from det6d_rt.train.distributed import RowSyncBatchNorm, end_process_group
dist.init_process_group("gloo")
group = weakref.ref(dist.group.WORLD)
r = dist.get_rank()
torch.manual_seed(0)
x = (torch.randn(13, 5, dtype=torch.float32) * 3 + 7)  # same draw on both ranks
w = torch.randn(13, 5)
bn = RowSyncBatchNorm(5)
with torch.no_grad():
    bn.weight.uniform_(0.5, 2.0); bn.bias.uniform_(-1, 1)
mine = x[:6] if r == 0 else x[6:]
mine = mine.clone().requires_grad_(True)
y = bn.train()(mine)
(y * (w[:6] if r == 0 else w[6:])).sum().backward()
dist.all_reduce(bn.weight.grad)
torch.save({"y": y.detach(), "gx": mine.grad, "gw": bn.weight.grad, "rm": bn.running_mean,
            "rv": bn.running_var}, sys.argv[1] + f".{r}")
end_process_group()
# nothing may keep the group (and rank 0's store server) alive until the interpreter's exit
gc.collect()
assert group() is None, "the default ProcessGroup outlived end_process_group()"
"""


def test_row_sync_batchnorm_equals_one_process(tmp_path):
    """2 gloo processes holding 6 and 7 rows = one BatchNorm over the 13 rows: output, input and
    weight gradients, running statistics; and no reference to the process group survives its
    destruction (torch's deprecated autograd all_reduce kept one, and a rank 0 ended once in
    'terminate called without an active exception' at exit)."""
    import socket

    script = tmp_path / "sbn.py"
    script.write_text(_SBN_CHILD)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [subprocess.Popen([sys.executable, str(script), str(tmp_path / "o")],
                              env=child_env(WORLD_SIZE=2, RANK=r, MASTER_ADDR="127.0.0.1",
                                            MASTER_PORT=port, OMP_NUM_THREADS=1),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for r in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(outs)
    a, b = (torch.load(tmp_path / f"o.{r}") for r in range(2))
    torch.manual_seed(0)
    x = (torch.randn(13, 5) * 3 + 7).requires_grad_(True)
    w = torch.randn(13, 5)
    ref = torch.nn.BatchNorm1d(5)
    with torch.no_grad():
        ref.weight.uniform_(0.5, 2.0)
        ref.bias.uniform_(-1, 1)
    y = ref.train()(x)
    (y * w).sum().backward()
    torch.testing.assert_close(torch.cat([a["y"], b["y"]]), y.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.cat([a["gx"], b["gx"]]), x.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a["gw"], ref.weight.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a["rm"], ref.running_mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a["rv"], ref.running_var, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_overfit_four_frames_finds_every_car(small_yaml, sim_data, tmp_path):
    """Overfit (no augmentation): 300 iterations on the 4 simulated frames; predict then finds
    every labelled car with ≥ 5 points at BEV IoU ≥ 0.5 and score ≥ 0.3 (slow: a few minutes; run
    with ``pytest -m slow``)."""
    import yaml

    from det6d_rt import ops
    from det6d_rt.data.augment import points_in_boxes_mask
    from det6d_rt.model import predict
    from det6d_rt.train import train
    from det6d_rt.train.dataset import KittiTrainDataset

    d = small_config_dict()
    d["DATA_CONFIG"]["DATA_AUGMENTOR"]["DISABLE_AUG_LIST"] = [
        s["NAME"] for s in d["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]]
    cfg_path = tmp_path / "overfit.yaml"
    cfg_path.write_text(yaml.safe_dump(d, sort_keys=False))
    out = tmp_path / "run"
    # batch 4 = the 4 frames every step: 300 looks at each frame
    hist = train(_args(cfg_path, sim_data, out, epochs=300, batch_size=4, max_iters=300,
                       lr=0.003))
    assert len(hist) == 300
    from det6d_rt.model import load_model

    model = load_model(out / "checkpoints" / "latest.pth")
    ds = KittiTrainDataset(sim_data, "all", model.config, training=False)
    found = missed = 0
    for i in range(len(ds)):
        item = ds[i]
        det = predict(model, item["points"], preprocessed=True)
        gt = item["gt_boxes"]
        npts = points_in_boxes_mask(item["points"], gt).sum(0)
        gt = gt[npts >= 5]
        keep = det["scores"] >= 0.3
        boxes = det["boxes"][keep]
        for g in gt:
            iou = ops.iou_bev(g[None].astype(np.float32), boxes.astype(np.float32)) \
                if len(boxes) else np.zeros((1, 0))
            if iou.size and iou.max() >= 0.5:
                found += 1
            else:
                missed += 1
    assert found > 0 and missed == 0, (found, missed, hist[-1])


def test_sigterm_writes_a_checkpoint_and_resumes(small_yaml, sim_data, tmp_path):
    """`kill` (SIGTERM) of a running det6d-train: exit 130 after writing a checkpoint at the last
    finished iteration, from which --resume continues."""
    import signal
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "det6d_rt.train", str(small_yaml), "--data", str(sim_data),
           "--split", "all", "--out", str(out), "--epochs", "50", "--batch-size", "1",
           "--ckpt-every", "0", "--threads", "1", "--no-progress"]
    p = subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    log = out / "log.jsonl"
    t0 = time.time()
    while time.time() - t0 < 240:
        if log.is_file() and sum(1 for ln in log.read_text().splitlines() if '"it"' in ln) >= 2:
            break
        time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    text = p.communicate(timeout=240)[0]
    assert p.returncode == 130, text
    assert "interrupted; a checkpoint was written" in text
    from det6d_rt.model.checkpoint import read_checkpoint
    from det6d_rt.train.logging import read_log

    _, meta = read_checkpoint(out / "checkpoints" / "latest.pth")
    events = [r for r in read_log(out) if r.get("event") == "interrupted"]
    assert len(events) == 1 and meta["it"] == events[0]["it"] >= 2
