"""Detector latency on a 16384-point real KITTI frame: p50/p90, per-stage breakdown, FLOPs, RSS.

    PYTHONPATH=python:export python benchmarks/bench_detector.py [--threads 2] [--repeats 30]
    ... bench_detector.py --model det6d_car_sim [--checkpoint PTH] [--scan SCAN.bin --calib C.txt]
    ... bench_detector.py --model det6d_car_sim --precision int8[,bf16] --survey [--repeats 10]

Input: the official case A input (KITTI 000000 sampled to 16384 points) with the case A checkpoint
(default Det6D config, random weights) when the shared reference data is present; otherwise KITTI
000001 preprocessed with a random-weight checkpoint of the default config (same work per frame).
Before anything is timed, the detections are checked against a reference and the run stops with
exit status 1 on a mismatch: the official case A detections (kept set, labels, boxes to 1e-3,
scores to 1e-4, the tolerances of tests/test_detector_case_a.py) for the case A input and
checkpoint; otherwise the PyTorch model on the same cloud (``det6d_export.verify.compare_with_model``:
the kept set end to end and every stage with the model's indices replayed).

``--model`` (a zoo name or an artifact folder) times a trained model instead — its work differs from
random weights' (other samples, other hit counts) — on ``--scan`` (a raw KITTI-layout ``.bin``,
camera-FOV cropped with ``--calib`` when the model was trained so) or KITTI ``--frame`` (default
000001), checked against its checkpoint (``--checkpoint``; a zoo model's
``training/model_only.pth`` by default, the checkpoint the artifact was exported from).

Also times: the PyTorch model forward (``det6d_rt.model``) on the same input and thread count when
that package is available; a raw ~120k-point scan end to end; the per-neighbour MLPs in the fused
C++ op (default) vs grouping → onnxruntime → segment max (``fused_mlp="none"``), per SA layer; and
the onnxruntime spinning variant; ``hold_pool=True`` against the default ``hold_pool=False``
(wall and process CPU time). Machines here are shared: report medians, and compare variants timed
in the same run.

``--survey`` (with ``--model`` and ``--precision``) times only the precision modes against fp32
(``compare_precisions``: interleaved, ``--repeats`` rounds) on each KITTI sample frame of the shared
folder, as the full 360° scan and (for a model trained on the camera field of view) cropped to it,
and on the built-in demo scene; each input's fp32 detections are checked against the checkpoint
first, as above. The frames differ in how many distinct neighbours the balls hold, which sets the
share of MLP work, hence the ratio: one frame is not the figure of a machine.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import KITTI, SHARED, cpu_name, kitti_frame, print_table, timeit, write_json  # noqa: E402

CASE_A = SHARED / "reference" / "official_de6d" / "case_a"


def executed_flops(artifact: Path, rec: dict, n_points: int) -> dict:
    """FLOPs of the Gemms actually executed in one run (rows per graph input × 2·in·out)."""
    import json

    import onnx
    from onnx import numpy_helper

    man = json.loads((artifact / "manifest.json").read_text())
    plan = man["pipeline"]

    fused_only = man["mlp_weights"].get("fused_only", [])
    dense_only = man["mlp_weights"].get("dense_only", [])
    if fused_only or dense_only:
        with np.load(artifact / man["mlp_weights"]["file"]) as z:
            shapes = {k: z[k].shape for k in z.files}

    def gemm_flops(name, rows_of):
        if name in fused_only:  # no ONNX file: the layers after the hoisted one, from the npz
            total = 0.0
            for sc, n_layers in enumerate(man["mlp_weights"]["mlps"][name]):
                for l in range(n_layers):
                    k, n = shapes[f"{name}.s{sc}.l{l}.wt"]
                    total += 2.0 * k * n * rows_of(f"v{sc}_")
            return total
        if name in dense_only:  # no ONNX file: its blocks' layers, from the npz (rows by block)
            total = 0.0
            for block, spec in man["mlp_weights"]["dense"][name].items():
                for l in range(spec["layers"]):
                    k, n = shapes[f"{name}.{block}.l{l}.wt"]
                    total += 2.0 * k * n * rows_of(block)
            return total
        model = onnx.load(str(artifact / man["graphs"][name]["file"]))
        inits = {i.name: numpy_helper.to_array(i).shape for i in model.graph.initializer}
        total = 0.0
        for node in model.graph.node:
            if node.op_type == "Gemm":
                k, n = inits[node.input[1]]
                total += 2.0 * k * n * rows_of(node.output[0])
        return total

    out = {}
    m_prev = n_points
    for i, layer in enumerate(plan["sa_layers"]):
        rows = {s: int(rec[f"sa{i}_scale{s}_rows"]) for s in range(len(layer["scales"]))}
        out[f"sa{i}_mlp"] = gemm_flops(
            layer["graphs"]["mlp"], lambda o: rows[int(o[1 : o.index("_")])]
        )
        m = sum(sp["num"] for sp in layer["samplers"])
        v = plan["vote"]["sample_range"][1] - plan["vote"]["sample_range"][0]
        out[f"sa{i}_post"] = gemm_flops(
            layer["graphs"]["post"], lambda o: v if o.startswith("vote") else m
        )
        if i == 0:
            out["sa0_pre"] = gemm_flops("sa0_pre", lambda o: m_prev)
        m_prev = m
    hs = plan["head_sa"]
    rows = {s: int(rec[f"head_sa_scale{s}_rows"]) for s in range(len(hs["scales"]))}
    out["head_mlp"] = gemm_flops(hs["graphs"]["mlp"], lambda o: rows[int(o[1 : o.index("_")])])
    v = rec["vote_xyz"].shape[0]
    out["head_pre"] = gemm_flops(hs["graphs"]["pre"], lambda o: v)
    out["head_post"] = gemm_flops(hs["graphs"]["post"], lambda o: v)
    return out


def check_detections(out, rec, artifact: Path, ckpt: Path, cfg, points, official: bool) -> str:
    """What the detections were checked against; SystemExit (status 1) naming the first mismatch."""

    def fail(what: str):
        raise SystemExit(
            f"bench_detector: detections differ from the reference ({what}); nothing timed. Is the "
            f"artifact {artifact} exported from {ckpt}?"
        )

    if official:
        z = np.load(CASE_A / "intermediates.npz")
        kept, want = np.asarray(rec["final_point_indices"]), z["final_point_indices"]
        if kept.shape != want.shape or not np.array_equal(kept, want):
            n = min(len(kept), len(want))
            first = next((i for i in range(n) if kept[i] != want[i]), n)
            fail(f"kept set: {len(kept)} vs official {len(want)} boxes, first difference at {first}")
        if not np.array_equal(out.labels, z["final_labels"]):
            fail("labels")
        for name, got, ref, atol in (
            ("boxes", out.boxes, z["final_boxes"], 1e-3),
            ("scores", out.scores, z["final_scores"], 1e-4),
        ):
            err = np.abs(got.astype(np.float64) - ref)
            if err.size and err.max() > atol:
                at = np.unravel_index(int(err.argmax()), err.shape)
                fail(f"{name}: max abs error {err.max():.3g} > {atol:g} at {tuple(map(int, at))}")
        return (
            f"official case A detections ({len(want)} boxes: same kept set and labels, boxes within "
            "1e-3, scores within 1e-4)"
        )
    from det6d_export.verify import compare_with_model

    lines = []
    results = compare_with_model(artifact, ckpt, cfg, points, log=lines.append)
    bad = [r for r in results if not r[3]]
    if bad:
        print("\n".join(lines))
        fail(f"{bad[0][0]}")
    if "final kept set" not in [r[0] for r in results]:
        # S-FPS near-ties flipped a few sampled indices (<= 1 %, what compare_with_model allows):
        # the end-to-end detections then differ legitimately and are not compared, but every
        # stage agrees with the model's indices replayed
        flips = sum(int(r[1]) for r in results if r[0].endswith("_sample_idx"))
        return (f"the PyTorch model ({len(results)} checks: every stage with the model's sample "
                f"indices replayed; end to end {flips} sampled indices flip by S-FPS near-ties, "
                "so the final sets were not compared)")
    return f"the PyTorch model ({len(results)} checks: kept set end to end, every stage replayed)"


def detector_rss_mb(artifact: Path, points: np.ndarray, threads: int) -> float:
    """Peak RSS of a fresh torch-free process that creates the Detector and runs 5 frames.

    Read from ``VmHWM`` (the peak of this process image only): ``ru_maxrss`` survives ``exec`` on
    Linux and so includes the forking parent's resident set (this benchmark holds torch: it
    reported 236-340 MB for a process whose own peak is 111 MB).
    """
    import subprocess

    npy = Path(tempfile.mkdtemp(prefix="bench_rss_")) / "points.npy"
    np.save(npy, points)
    code = (
        "import sys, resource, numpy as np; sys.modules['torch'] = None\n"
        "from det6d_rt import Detector\n"
        f"d = Detector({str(artifact)!r}, num_threads={threads}); p = np.load({str(npy)!r})\n"
        "for _ in range(5): d.run(p)\n"
        "try:\n"
        "    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
        "    print(int(hwm.split()[1]) / 1024)\n"
        "except (OSError, IndexError):\n"
        "    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _agreement(ref, other, iou_min: float = 0.7) -> dict:
    """Kept-box agreement of `other` with `ref` (Detections): the demo's greedy one-to-one pairing
    (det6d_rt.demo.match_ground_truth, `ref` as the truth) at BEV IoU >= iou_min, and the largest
    box deviations of the matched pairs."""
    from det6d_rt import ops
    from det6d_rt.demo import match_ground_truth

    m = match_ground_truth(other.boxes, other.scores, ref.boxes, min_iou=iou_min)
    pairs = [(int(i), j) for j, i in enumerate(m) if i >= 0]
    iou = ops.iou_bev(ref.boxes, other.boxes) if pairs else None
    out = {"ref": len(ref), "other": len(other), "matched": len(pairs)}
    if pairs:
        a = ref.boxes[[i for i, _ in pairs]].astype(np.float64)
        b = other.boxes[[j for _, j in pairs]].astype(np.float64)
        d = np.abs(a - b)
        ang = np.abs((a[:, 6:] - b[:, 6:] + np.pi) % (2 * np.pi) - np.pi)
        out.update(
            min_iou=float(min(iou[i, j] for i, j in pairs)),
            max_center_m=float(np.linalg.norm(a[:, :3] - b[:, :3], axis=1).max()),
            max_size_m=float(d[:, 3:6].max()),
            max_angle_rad=float(ang.max()),
            max_score=float(np.abs(ref.scores[[i for i, _ in pairs]]
                                   - other.scores[[j for _, j in pairs]]).max()),
        )
    return out


def compare_precisions(artifact, points, threads: int, repeats: int, modes, flops) -> dict:
    """p50 of each precision mode against fp32, interleaved run by run on the same input, the
    per-neighbour MLP stages' ms and G(FL)OP/s per mode, and the kept-box agreement with fp32."""
    from det6d_rt import Detector, _ext, ops

    dets = {m: Detector(artifact, num_threads=threads, precision=m) for m in modes}
    ran = {m: d.precision for m, d in dets.items()}
    cpu = cpu_name() or platform.processor() or "?"
    print(f"\nprecision modes on {cpu}: CPU path {_ext.cpu_isa()}, int8 kernel "
          f"{ops.mlp_int8_path()}, bf16 kernel {ops.mlp_bf16_path()}; ran {ran}")
    walls = {m: [] for m in dets}
    stages = {m: [] for m in dets}
    res = {}
    for m, d in dets.items():
        res[m] = d.run(points)  # warm-up
    for _ in range(repeats):
        for m, d in dets.items():
            t0 = time.perf_counter()
            r = d.run(points)
            walls[m].append((time.perf_counter() - t0) * 1e3)
            stages[m].append(r.timings)
    mlp_flops = sum(v for k, v in flops.items() if k.endswith("_mlp"))
    rows, out = [], {"cpu": cpu, "cpu_isa": _ext.cpu_isa(), "int8_path": ops.mlp_int8_path(),
                     "bf16_path": ops.mlp_bf16_path(),
                     "ran": ran, "modes": {}}
    base = float(np.median(walls["fp32"]))
    for m in dets:
        p50 = float(np.median(walls[m]))
        mlp = float(np.median([sum(v for k, v in t.items() if k.endswith(".mlp"))
                               for t in stages[m]]))
        agree = _agreement(res["fp32"], res[m])
        # each round times every mode back to back: the median of the rounds' ratios follows a
        # host whose speed drifts during the run better than the ratio of the medians
        paired = np.asarray(walls[m]) / np.asarray(walls["fp32"])
        pq = np.percentile(paired, [25, 50, 75])
        rows.append({"mode": m, "ran": ran[m], "p50 ms": p50, "ratio": p50 / base,
                     "paired ratio (IQR)": f"{pq[1]:.3f} ({pq[0]:.3f}-{pq[2]:.3f})",
                     "fused MLP ms": mlp, "G(FL)OP/s": mlp_flops / mlp / 1e6,
                     "kept": agree["other"], "matched@0.7": agree["matched"]})
        out["modes"][m] = {"p50_ms": p50, "p90_ms": float(np.percentile(walls[m], 90)),
                           "ratio_vs_fp32": p50 / base,
                           "paired_ratio_vs_fp32": [float(v) for v in pq], "mlp_ms": mlp,
                           "mlp_gops": mlp_flops / mlp / 1e6, "agreement_vs_fp32": agree}
    print_table(rows, list(rows[0]))
    for m in dets:
        if m != "fp32":
            print(f"{m} vs fp32 kept boxes: {out['modes'][m]['agreement_vs_fp32']}")
    return out


def compare_hold(det, artifact, points, threads: int, repeats: int) -> dict:
    """hold_pool=True (the C++ pool polls through the frame) against the default Detector
    (hold_pool=False: workers sleep after ~100 us between calls), interleaved: p50, paired ratio
    and process CPU time per run of each. Run it on an otherwise idle machine: under load the
    held pool is slower (Detector's docstring)."""
    from det6d_rt import Detector

    dets = {"hold": Detector(artifact, num_threads=threads, hold_pool=True), "no_hold": det}
    walls = {k: [] for k in dets}
    cpu = {k: 0.0 for k in dets}
    for d in dets.values():
        d.run(points)
    for _ in range(repeats):
        for k, d in dets.items():
            c0, t0 = time.process_time(), time.perf_counter()
            d.run(points)
            walls[k].append((time.perf_counter() - t0) * 1e3)
            cpu[k] += (time.process_time() - c0) * 1e3
    paired = np.asarray(walls["hold"]) / np.asarray(walls["no_hold"])
    out = {k: {"p50_ms": float(np.median(v)), "cpu_ms_per_run": cpu[k] / repeats}
           for k, v in walls.items()}
    out["paired_ratio_hold_vs_no_hold"] = float(np.median(paired))
    print(f"\npool hold (interleaved, {repeats} runs): hold_pool=True p50 {out['hold']['p50_ms']:.1f} "
          f"ms, CPU {out['hold']['cpu_ms_per_run']:.0f} ms/run | hold_pool=False "
          f"{out['no_hold']['p50_ms']:.1f} ms, CPU {out['no_hold']['cpu_ms_per_run']:.0f} ms/run | "
          f"paired ratio {out['paired_ratio_hold_vs_no_hold']:.3f}")
    return out


def model_input(plan, raw, **kw) -> np.ndarray:
    """The network's input points of a raw scan for a trained model's plan (seed 0; `kw`: the
    calibration and image shape of a camera-FOV crop)."""
    import det6d_rt

    return det6d_rt.preprocess.preprocess(raw, point_cloud_range=plan.point_cloud_range,
                                          num_points=plan.num_points, seed=0, **kw).points


def survey_inputs(plan, fov: bool):
    """(name, the network's input points) for each KITTI sample frame — the full scan, and when
    the model was trained on the camera field of view also the crop to it — and the demo scene
    (cropped like the demo: it has a calibration)."""
    from det6d_rt.data.calib import Calibration
    from det6d_rt.sim.demo import load_demo_scene

    velodyne = KITTI / "training" / "velodyne"
    frames = sorted(p.stem for p in velodyne.glob("*.bin"))
    if not frames:
        raise SystemExit(f"--survey: no KITTI sample frames in {velodyne}: set DET6D_SHARED")
    for f in frames:
        raw = kitti_frame(f)
        yield f"KITTI {f}", model_input(plan, raw)
        calib = KITTI / "training" / "calib" / f"{f}.txt"
        if fov and calib.is_file():
            yield f"KITTI {f} FOV", model_input(plan, raw, calib=Calibration.from_file(calib),
                                                image_shape=(375, 1242))
    s = load_demo_scene()
    kw = {"calib": s.calib, "image_shape": s.image_shape} if fov else {}
    yield "demo scene" + (" FOV" if fov else ""), model_input(plan, s.points, **kw)


def survey(args, artifact: Path, ckpt: Path, plan, fov: bool) -> int:
    """--survey: compare_precisions on every input of survey_inputs, then one summary table."""
    import os

    from det6d_rt import Detector

    modes = ["fp32"] + [m for m in args.precision.split(",") if m and m != "fp32"]
    print(f"survey: {args.model} ({ckpt.name}); modes {modes}; threads {args.threads}; "
          f"{args.repeats} interleaved rounds per input; load average {os.getloadavg()[0]:.1f}")
    det = Detector(artifact, num_threads=args.threads)
    rows, result = [], {"model": str(args.model), "threads": args.threads, "inputs": {}}
    for name, points in survey_inputs(plan, fov):
        out, rec = det.run_with_intermediates(points)
        checked = check_detections(out, rec, artifact, ckpt, None, points, False)
        print(f"\n{name}: {points.shape[0]} points; fp32 detections checked against {checked}")
        flops = executed_flops(artifact, rec, points.shape[0])
        res = compare_precisions(artifact, points, args.threads, args.repeats, modes, flops)
        result["inputs"][name] = {"points": int(points.shape[0]), "checked_against": checked,
                                  "executed_flops": flops, **res}
        row = {"input": name, "MLP GFLOP": sum(v for k, v in flops.items()
                                               if k.endswith("_mlp")) / 1e9,
               "fp32 p50 ms": res["modes"]["fp32"]["p50_ms"]}
        for m in modes[1:]:
            r = res["modes"][m]
            row[f"{m} p50 ms"] = r["p50_ms"]
            row[f"{m} ratio"] = r["ratio_vs_fp32"]
            row[f"{m} paired"] = r["paired_ratio_vs_fp32"][1]
            row[f"{m} kept/matched"] = (f"{r['agreement_vs_fp32']['other']}/"
                                        f"{r['agreement_vs_fp32']['matched']} of "
                                        f"{r['agreement_vs_fp32']['ref']}")
        rows.append(row)
    cpu = result["inputs"][rows[0]["input"]]["cpu"]
    print(f"\nsurvey summary on {cpu} (CPU path {result['inputs'][rows[0]['input']]['cpu_isa']}, "
          f"int8 kernel {result['inputs'][rows[0]['input']]['int8_path']}); ratio: a mode's p50 / "
          "fp32's p50; paired: the median of the rounds' ratios")
    print_table(rows, list(rows[0]))
    result["summary"] = rows
    out = write_json(f"bench_detector_{Path(str(args.model)).name}_survey", result)
    print(f"wrote {out}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument(
        "--artifact", type=Path, default=None, help="existing artifact (default: export one)"
    )
    ap.add_argument("--no-torch", action="store_true", help="skip the PyTorch baseline")
    ap.add_argument("--torch-repeats", type=int, default=5)
    ap.add_argument(
        "--frame",
        default=None,
        help="KITTI frame id to preprocess to 16384 points instead of the case_a input",
    )
    ap.add_argument(
        "--no-variants", action="store_true", help="skip the ORT-MLP, ORT spinning and pool-hold variants"
    )
    ap.add_argument("--model", default=None,
                    help="a trained model: zoo name or artifact folder (see the docstring)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="the checkpoint --model was exported from (the detections are checked "
                    "against it)")
    ap.add_argument("--scan", type=Path, default=None, help="raw scan (.bin) for --model")
    ap.add_argument("--calib", type=Path, default=None, help="KITTI calibration of --scan")
    ap.add_argument("--precision", default=None,
                    help="comma-separated modes to time against fp32 in the same run, interleaved "
                    "(e.g. int8; the artifact needs its int8 calibration)")
    ap.add_argument("--survey", action="store_true",
                    help="with --model and --precision: the modes against fp32 on every KITTI sample "
                    "frame (full scan and camera FOV) and the demo scene, nothing else")
    args = ap.parse_args()
    if args.survey and (args.model is None or not args.precision):
        ap.error("--survey: needs --model and --precision")

    import det6d_rt
    from det6d_rt import Detector

    tmp = Path(tempfile.mkdtemp(prefix="bench_det6d_"))
    if args.model is not None:
        from det6d_rt import zoo

        artifact = Path(zoo.resolve(args.model))
        ckpt = args.checkpoint or artifact / "training" / "model_only.pth"
        if not ckpt.is_file():
            ap.error(f"--checkpoint: expected the checkpoint {args.model} was exported from "
                     f"({ckpt} does not exist)")
        cfg = None  # the checkpoint's own resolved config
        from det6d_rt.runtime.artifact import load_manifest

        man = load_manifest(artifact)
        fov = bool(man["config"].get("DATA_CONFIG", {}).get("FOV_POINTS_ONLY", False))
        if args.survey:
            return survey(args, artifact, ckpt, man["_plan"], fov)
        if args.scan is not None:
            from det6d_rt.data.kitti import read_velodyne

            raw, name = read_velodyne(args.scan), str(args.scan)
        else:
            raw, name = kitti_frame(args.frame or "000001"), f"KITTI {args.frame or '000001'}"
        calib = None
        if args.calib is not None:
            from det6d_rt.data.calib import Calibration

            calib = Calibration.from_file(args.calib)
        kw = {"calib": calib, "image_shape": (375, 1242)} if (fov and calib is not None) else {}
        plan = man["_plan"]
        points = model_input(plan, raw, **kw)
        source = (f"{name} preprocessed to {points.shape[0]} points"
                  + (" (camera FOV)" if kw else "") + f" + {args.model} ({ckpt.name})")
        args.artifact = artifact
    elif CASE_A.is_dir():
        ckpt, cfg = CASE_A / "checkpoint_seed1.pth", CASE_A / "det6d_car_reconstructed.yaml"
        points = np.load(CASE_A / "input_points.npy")
        source = "case_a input (KITTI 000000, 16384 points) + case_a checkpoint"
        if args.frame:
            points = det6d_rt.preprocess.preprocess(kitti_frame(args.frame), seed=0).points
            source = f"KITTI {args.frame} preprocessed to 16384 points + case_a checkpoint"
    else:
        from det6d_export.random_checkpoint import write_random_checkpoint

        ckpt, cfg = write_random_checkpoint(tmp / "random.pth"), None
        pre = det6d_rt.preprocess.preprocess(kitti_frame("000001"), seed=0)
        points = pre.points
        source = "KITTI 000001 preprocessed to 16384 points + random weights (default config)"
    artifact = args.artifact
    if artifact is None:
        from det6d_export.exporter import export_artifact

        artifact = export_artifact(ckpt, cfg, tmp / "artifact", log=lambda s: None)
    import os

    print(
        f"input: {source}; threads {args.threads}; load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} CPUs (a shared machine: compare the variants timed in this run)"
    )

    det = Detector(artifact, num_threads=args.threads)
    out, rec = det.run_with_intermediates(points)
    official = CASE_A.is_dir() and not args.frame and args.model is None
    checked = check_detections(out, rec, Path(artifact), ckpt, cfg, points, official)
    print(f"detections checked against {checked}")
    stage_samples = []

    def run():
        stage_samples.append(det.run(points).timings)

    cpu0 = time.process_time()
    stats = timeit(run, repeats=args.repeats, warmup=3)
    cpu_ms = (time.process_time() - cpu0) * 1e3 / (args.repeats + 3)
    stage_samples = stage_samples[3:]
    stages = {k: float(np.median([t[k] for t in stage_samples])) for k in stage_samples[0]}
    rss_mb = detector_rss_mb(Path(artifact), points, args.threads)
    flops = executed_flops(Path(artifact), rec, points.shape[0])

    import json

    padded = json.loads((Path(artifact) / "manifest.json").read_text())["stats"]["padded_mlp_flops"]
    total_flops = sum(flops.values())
    mlp_ms = sum(v for k, v in stages.items() if k.endswith((".pre", ".mlp", ".post")))

    def stage_flops(stage):
        key = {"sa0.pre": "sa0_pre", "head.post": "head_post"}.get(stage)
        if key is None and stage.endswith((".mlp", ".post")):
            key = stage.replace("head_sa.mlp", "head_mlp").replace(".", "_")
        return flops.get(key, 0.0) + (
            flops.get("head_pre", 0.0) if stage == "head_sa.group" else 0.0
        )

    rows = [
        {
            "stage": k,
            "median_ms": v,
            "GFLOP": stage_flops(k) / 1e9 or None,
            "GFLOP/s": (stage_flops(k) / v / 1e6) if stage_flops(k) else None,
        }
        for k, v in stages.items()
    ]
    print_table(rows, ["stage", "median_ms", "GFLOP", "GFLOP/s"])
    print(
        f"\nDetector p50 {stats['median_ms']:.1f} ms  p90 {stats['p90_ms']:.1f} ms  "
        f"(n={stats['n']})"
    )
    print(
        f"executed GEMM FLOPs {total_flops / 1e9:.2f} G vs padded {padded / 1e9:.1f} G "
        f"({padded / total_flops:.1f}x fewer); MLP stages (.pre/.mlp/.post: onnxruntime or the C++ "
        f"ops) {mlp_ms:.1f} ms → "
        f"{total_flops / mlp_ms / 1e6:.0f} GFLOP/s; whole run "
        f"{total_flops / stats['median_ms'] / 1e6:.0f} GFLOP/s"
    )
    print(
        f"process CPU time per run {cpu_ms:.0f} ms (all threads; ~= the wall time x threads an "
        "idle machine "
        f"would need)"
    )
    print(
        f"peak RSS of a torch-free process that loads the artifact and runs 5 frames: {rss_mb:.0f} "
        "MB"
    )

    result = {
        "input": source,
        "threads": args.threads,
        "detector": stats,
        "stages_median_ms": stages,
        "executed_flops": flops,
        "executed_flops_total": total_flops,
        "padded_flops": padded,
        "peak_rss_mb": rss_mb,
        "cpu_ms_per_run": cpu_ms,
        "backends": det.backends,
        "checked_against": checked,
    }

    # raw scan end to end (crop + official sampling inside run)
    raw = kitti_frame("000000")
    raw_samples = []
    raw_stats = timeit(lambda: raw_samples.append(det.run(raw).timings), repeats=10, warmup=1)
    pre_ms = float(np.median([t["preprocess"] for t in raw_samples[1:]]))
    print(
        f"raw scan {raw.shape[0]} points: p50 {raw_stats['median_ms']:.1f} ms, of which preprocess "
        f"(validation + crop + sampling) {pre_ms:.2f} ms"
    )
    from det6d_rt.preprocess import preprocess

    pp = timeit(lambda: preprocess(raw, seed=0), repeats=20, warmup=2)
    print(f"  det6d_rt.preprocess alone on the raw scan: {pp['median_ms']:.2f} ms")
    result.update(
        raw_scan={
            "points": int(raw.shape[0]),
            **raw_stats,
            "preprocess_stage_ms": pre_ms,
            "preprocess_only_ms": pp["median_ms"],
        }
    )

    fused_only = bool(det.manifest["mlp_weights"].get("fused_only"))
    if fused_only and not args.no_variants:
        print("\nvariants skipped: a fused-only artifact has no onnxruntime MLP graphs")
    if not args.no_variants and not fused_only:
        # same run, interleaved: default vs the onnxruntime MLP path; then, separately (its
        # spinning workers would slow whichever detector runs after it), vs allow_spinning
        variants = {
            "default": det,
            "ort_mlp": Detector(artifact, num_threads=args.threads, fused_mlp="none"),
        }
        walls = {k: [] for k in variants}
        vstages = {k: [] for k in variants}
        for _ in range(args.repeats):
            for k, d in variants.items():
                t0 = time.perf_counter()
                r = d.run(points)
                walls[k].append((time.perf_counter() - t0) * 1e3)
                vstages[k].append(r.timings)
        spin = Detector(artifact, num_threads=args.threads, allow_spinning=True)
        walls["spin"] = []
        for _ in range(max(5, args.repeats // 3)):
            t0 = time.perf_counter()
            spin.run(points)
            walls["spin"].append((time.perf_counter() - t0) * 1e3)
        del spin
        p50 = {k: float(np.median(v)) for k, v in walls.items()}
        print(
            f"\ninterleaved p50: default {p50['default']:.1f} ms | per-neighbour MLPs in "
            f"onnxruntime (fused_mlp='none') {p50['ort_mlp']:.1f} ms; then ORT allow_spinning=1 "
            f"alone {p50['spin']:.1f} ms"
        )

        def sa_ms(k, tag):
            parts = ("group", "mlp", "pool")
            per_run = [sum(t.get(f"{tag}.{s}", 0.0) for s in parts) for t in vstages[k]]
            return float(np.median(per_run))

        tags = [f"sa{i}" for i in range(len(det.pipeline.layers))] + ["head_sa"]
        graphs = [layer.graphs.mlp for layer in det.pipeline.layers] + [
            det.pipeline.head.graphs.mlp
        ]
        rows = []
        for tag, g in zip(tags, graphs):
            fl = flops.get(g, 0.0)
            a, b = sa_ms("ort_mlp", tag), sa_ms("default", tag)
            rows.append(
                {
                    "layer": tag,
                    "GFLOP": fl / 1e9,
                    "ort group+mlp+pool ms": a,
                    "default ms": b,
                    "default backend": det.backends.get(g, "onnxruntime"),
                    "default GFLOP/s": fl / b / 1e6 if b else None,
                    "speedup": a / b if b else None,
                }
            )
        print_table(rows, list(rows[0]))
        result["variants"] = {
            "default_p50_ms": p50["default"],
            "ort_mlp_p50_ms": p50["ort_mlp"],
            "spin_p50_ms": p50["spin"],
            "per_layer": rows,
        }

    if not args.no_variants:
        result["hold_pool"] = compare_hold(det, artifact, points, args.threads, args.repeats)

    if args.precision:
        result["precision"] = compare_precisions(
            artifact, points, args.threads, args.repeats,
            ["fp32"] + [m for m in args.precision.split(",") if m and m != "fp32"], flops)

    if not args.no_torch:
        try:
            import torch

            from det6d_rt import model as tm
        except ImportError as e:
            print(f"PyTorch baseline skipped: {e}")
        else:
            torch.set_num_threads(args.threads)
            net = tm.load_model(ckpt, config=cfg)
            with torch.no_grad():
                tstats = timeit(lambda: net(points), repeats=args.torch_repeats, warmup=1)
            ratio = tstats["median_ms"] / stats["median_ms"]
            print(
                "PyTorch model forward (det6d_rt.model, eager, its point ops in C++, no "
                "post-processing) "
                f"p50 {tstats['median_ms']:.0f} ms (n={tstats['n']}) → Detector is {ratio:.1f}x "
                "faster"
            )
            result["torch_forward"] = tstats
            result["speedup_vs_torch"] = ratio
    tag = (f"_{Path(str(args.model)).name}" if args.model else "") + (
        f"_{args.frame}" if args.frame else "") + (f"_{args.scan.stem}" if args.scan else "")
    out = write_json("bench_detector" + tag, result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
