"""det6d_rt.Detector without shared data: inputs, artifact errors, threads, results, no torch."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest

from helpers import child_env, random_artifact

ENV = child_env()  # the child imports the same det6d_rt as this process


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    return random_artifact(tmp_path_factory.mktemp("rt"), seed=5)


@pytest.fixture(scope="module")
def detector(artifact):
    from det6d_rt import Detector

    return Detector(artifact, num_threads=2)


@pytest.fixture(scope="module")
def scene():
    from det6d_rt.data.synthetic import synthetic_scene

    return synthetic_scene(20000, seed=2)


@pytest.fixture(scope="module")
def scene_result(detector, scene):
    return detector.run(scene)


def test_result_fields(scene_result, detector):
    det = scene_result
    assert det.boxes.dtype == np.float32 and det.boxes.shape == (len(det), 9)
    assert det.scores.dtype == np.float32 and det.labels.dtype == np.int64
    assert len(det) > 0
    assert np.all(np.diff(det.scores) <= 0)
    assert np.all(det.scores >= detector.post.score_thresh)
    assert set(det.names) <= set(detector.class_names)
    for stage in (
        "preprocess",
        "sa0.sample",
        "sa0.group",
        "sa0.mlp",
        "head_sa.mlp",
        "nms",
        "total",
    ):
        assert stage in det.timings
    # the ORT path pools in a stage of its own; the fused C++ op pools inside its ".mlp" stage
    fused = detector.backends.get("sa0_mlp") == "c++ fused"
    assert ("sa0.pool" in det.timings) != fused
    assert det.num_input == 20000 and det.num_dropped == 0
    d = det.to_dict()
    assert json.loads(json.dumps(d))["labels"] == det.labels.tolist()
    assert "boxes" in repr(det)


@pytest.mark.parametrize("n_points", [2000, 20000])
def test_copies_computed_once_equal_copies_computed_each(detector, monkeypatch, n_points):
    """A scan with fewer points than the network's 16384 is padded with copies of its rows: each
    SA layer computes a centre that is a copy once and copies its pooled features back. Forcing
    the other branch at every layer (every copy computed, or np.unique on distinct centres) gives
    the same bits."""
    from det6d_rt.data.synthetic import synthetic_scene
    from det6d_rt.runtime import detector as D

    pts = synthetic_scene(n_points, seed=4)
    seen, real = [], D._copies
    monkeypatch.setattr(D, "_copies", lambda ids: seen.append(real(ids)) or seen[-1])
    want = detector.run(pts)
    # 2000 points: the 4096 centres of SA layer 0 repeat some; 20000: they do not (later layers'
    # sampler pairs may pick one point twice)
    assert (seen[0] is None) == (n_points >= 4096), seen

    def other_branch(ids):  # every copy computed, or distinct centres put through the mapping
        if real(ids) is not None:
            return None
        n = ids.size
        return np.arange(n)[::-1].copy(), np.arange(n)[::-1].copy()

    monkeypatch.setattr(D, "_copies", other_branch)
    got = detector.run(pts)
    assert len(want) > 0
    np.testing.assert_array_equal(got.boxes, want.boxes)
    np.testing.assert_array_equal(got.scores, want.scores)


def _copies_by_sort(ids):
    """The plain reference: ids grouped by sorting (np.unique)."""
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    return first, inverse


@pytest.mark.parametrize("ids", [[5, 0, 9, 1], [], [7], [5, 0, 9, 5], [3, 3, 3], [0, 2, 0, 2, 1, 7, 7]])
def test_copies(ids):
    from det6d_rt.runtime.detector import _copies

    ids = np.asarray(ids, np.int64)
    got = _copies(ids)
    first, _ = _copies_by_sort(ids)
    if first.size == ids.size:
        assert got is None
        return
    reps, inverse = got
    # one representative per distinct id, and every position maps to one holding its id
    assert sorted(ids[reps].tolist()) == sorted(set(ids.tolist()))
    np.testing.assert_array_equal(ids[reps][inverse], ids)


def test_deterministic_and_order_of_threads(artifact, detector, scene, scene_result):
    from det6d_rt import Detector

    again = detector.run(scene)
    np.testing.assert_array_equal(again.boxes, scene_result.boxes)
    one = Detector(artifact, num_threads=1).run(scene)
    assert len(one) == len(scene_result)
    np.testing.assert_allclose(one.boxes, scene_result.boxes, atol=1e-4)
    from det6d_rt import ops

    ops.set_num_threads(2)


def test_run_from_several_threads(detector, scene, scene_result):
    results, errors = [None] * 4, []

    def work(k):
        try:
            results[k] = detector.run(scene)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for r in results:
        np.testing.assert_array_equal(r.boxes, scene_result.boxes)


def test_nonfinite_rows_dropped_and_counted(detector, scene, scene_result):
    bad = np.concatenate(
        [
            scene,
            np.full((3, 4), np.nan, np.float32),
            np.asarray([[np.inf, 0, 0, 0], [1, -np.inf, 0, 0]], np.float32),
        ]
    )
    det = detector.run(bad)
    assert det.num_dropped == 5 and det.num_input == scene.shape[0] + 5
    np.testing.assert_array_equal(det.boxes, scene_result.boxes)


def test_float64_input(detector, scene, scene_result):
    det = detector.run(scene.astype(np.float64))
    np.testing.assert_array_equal(det.boxes, scene_result.boxes)


@pytest.mark.parametrize("n", [0, 1, 5])
def test_tiny_and_empty_inputs(detector, n):
    """n copies of one point. No point: no detection. Otherwise the sampling repeats the rows up to
    the network's point count, so the network sees the same cloud (num_points copies) for every
    n >= 1; all centres then carry the same features, every candidate is the same box, and NMS
    (IoU 1 > threshold) keeps at most one."""
    p = np.asarray([[10.0, 1.0, -1.0, 0.3]], np.float32)
    det = detector.run(np.tile(p, (n, 1)))
    assert det.num_input == n and det.num_in_range == n and det.num_dropped == 0
    assert det.boxes.shape == (len(det), 9) and len(det) == len(det.scores) == len(det.labels)
    if n == 0:
        assert len(det) == 0
        return
    assert detector.post.nms_thresh < 1.0
    full = detector.run(np.tile(p, (detector.pipeline.num_points, 1)))
    assert len(det) <= 1
    np.testing.assert_array_equal(det.boxes, full.boxes)
    np.testing.assert_array_equal(det.scores, full.scores)
    np.testing.assert_array_equal(det.labels, full.labels)


def test_all_points_out_of_range(detector):
    pts = np.asarray([[-5.0, 0.0, 0.0, 0.1]] * 100, np.float32)
    det = detector.run(pts)
    assert len(det) == 0 and det.num_in_range == 0


def test_two_million_points(detector, rng):
    """The crop keeps scan order and the seeded sampling sees the cropped rows only: the result is
    the one of the in-range rows alone. In range: x and y inside the plan's range, inclusive,
    compared in float64 (README, preprocess)."""
    pts = rng.uniform([-80, -80, -3, 0], [80, 80, 2, 1], (2_000_000, 4)).astype(np.float32)
    x0, y0, _, x1, y1, _ = (float(v) for v in detector.pipeline.point_cloud_range)
    x, y = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    det = detector.run(pts)
    assert det.num_input == 2_000_000 and det.num_in_range == np.count_nonzero(inside)
    assert det.num_in_range > detector.pipeline.num_points  # the sampling path, not the padding one
    alone = detector.run(pts[inside])
    assert alone.num_in_range == det.num_in_range
    np.testing.assert_array_equal(det.boxes, alone.boxes)
    np.testing.assert_array_equal(det.scores, alone.scores)


@pytest.mark.parametrize(
    "points, exc, match",
    [
        (np.zeros((10, 3), np.float32), ValueError, r"expected shape \(N, 4\).*got \(10, 3\)"),
        (np.zeros((10, 5), np.float32), ValueError, r"expected shape \(N, 4\)"),
        (np.zeros(12, np.float32), ValueError, r"expected shape \(N, 4\).*got \(12,\)"),
        (
            np.zeros((10, 4), np.int32),
            TypeError,
            r"float32 or float64 array of shape \(N, 4\).*int32",
        ),
        (np.zeros((10, 4), np.float16), TypeError, r"float16"),
        (np.zeros((10, 4), bool), TypeError, r"bool"),
        (np.array([["a", "b", "c", "d"]]), TypeError, r"shape \(N, 4\)"),
        ("points", TypeError, r"shape \(N, 4\)"),
        ([[1, 2], [3]], TypeError, r"shape \(N, 4\)"),
    ],
)
def test_bad_input(detector, points, exc, match):
    with pytest.raises(exc, match=match):
        detector.run(points)


def test_bad_options(artifact):
    from det6d_rt import Detector

    with pytest.raises(ValueError, match="num_threads"):
        Detector(artifact, num_threads=0)
    with pytest.raises(ValueError, match="score_threshold"):
        Detector(artifact, score_threshold=1.5)
    with pytest.raises(TypeError, match="nms_threshold"):
        Detector(artifact, nms_threshold="x")


def test_thresholds_override(artifact, scene, scene_result):
    from det6d_rt import Detector

    det = Detector(artifact, num_threads=2, score_threshold=0.0, max_detections=7).run(scene)
    assert len(det) == 7
    loose = Detector(artifact, num_threads=2, nms_threshold=1.0).run(scene)
    assert len(loose) >= len(scene_result)


# ---- artifact errors ---------------------------------------------------------------------------


def _copy(artifact, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(artifact, dst)
    return dst


def test_missing_artifact(tmp_path):
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    with pytest.raises(ArtifactError, match=r"nothing: artifact not found"):
        Detector(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArtifactError, match=r"empty/manifest\.json: artifact manifest not found"):
        Detector(tmp_path / "empty")


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.update(schema_version=99), r"field 'schema_version' is 99"),
        (lambda m: m.pop("pipeline"), r"field 'pipeline' is missing"),
        (lambda m: m.update(format="other"), r"field 'format'"),
        (
            lambda m: m["graphs"]["sa1_mlp"].update(sha256="0" * 64),
            r"sa1_mlp\.onnx.*graphs\.sa1_mlp\.sha256",
        ),
        (
            lambda m: m["graphs"]["head_post"].update(file="gone.onnx"),
            r"gone\.onnx.*graphs\.head_post\.file",
        ),
        (lambda m: m["graphs"].pop("head_mlp"), r"field 'graphs\.head_mlp' is missing"),
        (lambda m: m["pipeline"].pop("sa_layers"), r"field 'pipeline\.sa_layers' is missing"),
        (lambda m: m["graphs"]["sa0_post"].update(outputs=["x"]), r"graphs\.sa0_post\.outputs"),
        (
            lambda m: m["mlp_weights"].update(sha256="0" * 64),
            r"mlp_weights\.npz: sha256 does not match field 'mlp_weights\.sha256'",
        ),
        (
            lambda m: m["mlp_weights"].update(file="gone.npz"),
            r"gone\.npz: weights file named by field 'mlp_weights\.file' is missing",
        ),
        (lambda m: m.pop("mlp_weights"), r"field 'mlp_weights' is missing"),
        (
            lambda m: m["mlp_weights"].update(center_terms=[]),
            r"field 'mlp_weights\.center_terms' must list every SA layer's MLP graph.*'sa0_mlp' "
            r"is not listed",
        ),
        (
            lambda m: m["mlp_weights"]["mlps"].update(sa0_mlp=["x"]),
            r"field 'mlp_weights\.mlps\.sa0_mlp' must be a list of layer counts",
        ),
    ],
)
def test_bad_manifest(artifact, tmp_path, edit, match):
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    dst = _copy(artifact, tmp_path)
    man = json.loads((dst / "manifest.json").read_text())
    edit(man)
    (dst / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ArtifactError, match=match):
        Detector(dst)


def test_corrupt_files(artifact, tmp_path):
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    dst = _copy(artifact, tmp_path)
    (dst / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match=r"manifest\.json: not valid JSON"):
        Detector(dst)
    dst2 = _copy(artifact, tmp_path / "b")
    g = dst2 / "sa0_mlp.onnx"
    g.write_bytes(g.read_bytes()[:100])
    with pytest.raises(ArtifactError, match=r"sa0_mlp\.onnx: sha256"):
        Detector(dst2)
    with pytest.raises(ArtifactError, match=r"sa0_mlp\.onnx: onnxruntime cannot load"):
        Detector(dst2, verify_checksums=False)


# ---- no torch ----------------------------------------------------------------------------------


def test_runs_with_torch_blocked(artifact):
    code = f"""
import sys
sys.modules['torch'] = None
import numpy as np
import det6d_rt
from det6d_rt import Detector
det = Detector({str(artifact)!r}, num_threads=2)
rng = np.random.default_rng(0)
pts = rng.uniform([0, -40, -2, 0], [70, 40, 1, 1], (30000, 4)).astype(np.float32)
r = det.run(pts)
assert r.boxes.shape[1] == 9
roots = ('torch', 'det6d_export', 'onnx')
bad = [m for m, v in sys.modules.items() if v is not None and m.split('.')[0] in roots]
assert not bad, bad
print('ok', len(r))
"""
    r = subprocess.run(
        [sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok")


def test_retain_malloc_keeps_frames_from_faulting_pages_in():
    """Detector(retain_malloc=True) (the default) sets glibc to keep freed memory: after warm-up a
    frame faults almost no page in. Against glibc's default 128 KiB mmap threshold, the frame's
    MB-sized arrays are fresh mmaps that fault their pages in again, every frame. The False arm
    pins that threshold: left alone, glibc raises it dynamically after the first frees, and whether
    the heap is then trimmed and regrown depends on the run (usually ~2 000-2 600 faults a frame;
    one CI run saw 0, which made an unpinned comparison flaky). The shipped model (fused-only: its
    dense stages return numpy arrays; a test artifact's graphs allocate in onnxruntime's arena).
    Child processes: the setting is process-wide."""
    code = """
import ctypes, resource, sys
import numpy as np
from det6d_rt import Detector
try:
    ctypes.CDLL('libc.so.6').mallopt
except (OSError, AttributeError):
    print('noglibc'); sys.exit(0)
if sys.argv[1] == '0':
    ctypes.CDLL('libc.so.6').mallopt(-3, 128 << 10)  # M_MMAP_THRESHOLD: the static default
det = Detector('det6d_car_sim', num_threads=2, retain_malloc=sys.argv[1] == '1')
rng = np.random.default_rng(0)
pts = rng.uniform([0, -40, -2, 0], [70, 40, 1, 1], (60000, 4)).astype(np.float32)
for _ in range(3):
    det.run(pts)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    det.run(pts)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5)
"""
    faults = {}
    for flag in ("0", "1"):
        r = subprocess.run([sys.executable, "-c", code, flag], env=ENV, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        if r.stdout.startswith("noglibc"):
            pytest.skip("not glibc")
        faults[flag] = float(r.stdout.split()[-1])
    assert faults["1"] < 200 and faults["1"] * 4 < faults["0"], faults


def test_demo_on_bundled_scene(artifact, detector, capsys):
    """The demo prints the random-weights note, the counts of the bundled 60000-point scene and its
    top 10 detections: those of Detector.run on that scene, at the printed precision."""
    from det6d_rt.data.synthetic import synthetic_scene
    from det6d_rt.runtime.__main__ import main

    assert main([str(artifact), "--repeats", "1", "--threads", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    want = detector.run(synthetic_scene(60000, seed=0))
    assert out[0].startswith("NOTE: this artifact has RANDOM weights")
    summary = next(line for line in out if line.startswith("synthetic scene:"))
    assert summary.startswith(f"synthetic scene: 60000 points ({want.num_dropped} non-finite")
    assert f"{want.num_in_range} in range) → {len(want)} detections" in summary
    head = next(i for i, line in enumerate(out) if line.split()[:2] == ["class", "score"])
    rows = [line.split() for line in out[head + 1 :]]
    assert len(rows) == min(10, len(want)) > 0
    for r, name, score, box in zip(rows, want.names, want.scores, want.boxes):
        assert r[0] == name
        np.testing.assert_allclose(float(r[1]), score, rtol=0, atol=5e-4 + 1e-6)
        got = np.array([float(v) for v in r[2:]])
        # printed with 2 decimals for x .. dz, 3 for the angles
        np.testing.assert_allclose(got[:6], box[:6], rtol=0, atol=5e-3 + 1e-5)
        np.testing.assert_allclose(got[6:], box[6:], rtol=0, atol=5e-4 + 1e-6)


def test_to_kitti(detector, scene_result, kitti_dir):
    from det6d_rt.data.calib import Calibration

    calib = Calibration.from_file(kitti_dir / "training" / "calib" / "000001.txt")
    from det6d_rt.data.kitti import in_image

    assert len(scene_result.to_kitti(calib)) == len(scene_result)  # no image: every box
    lines = scene_result.to_kitti(calib, image_shape=(375, 1242))
    inside = np.flatnonzero(in_image(scene_result.boxes, calib, (375, 1242)))
    assert 0 < len(inside) < len(scene_result)  # the scene has boxes outside the camera's view
    assert len(lines) == len(inside)  # those are left out (KITTI evaluates the image only)
    cols = lines[0].split()
    assert cols[0] in detector.class_names and len(cols) == 18
    h, w, l = map(float, cols[8:11])
    b = scene_result.boxes[inside[0]]
    np.testing.assert_allclose([l, h, w], [b[3], b[5], b[4]], atol=1e-3)
    assert float(cols[15]) == pytest.approx(float(scene_result.scores[inside[0]]), abs=1e-4)
    for line in lines:
        c = [float(v) for v in line.split()[1:]]
        assert c[5] > c[3] and c[6] > c[4]  # 2D box of positive width and height
        assert -np.pi <= c[2] < np.pi and -np.pi <= c[13] < np.pi  # alpha, rotation_y wrapped


def test_fov_crop(detector, scene, kitti_dir):
    from det6d_rt.data.calib import Calibration

    calib = Calibration.from_file(kitti_dir / "training" / "calib" / "000001.txt")
    det = detector.run(scene, calib=calib, image_shape=(375, 1242))
    assert 0 < det.num_in_range < scene.shape[0]
    behind = scene.copy()
    behind[:, 1] = 39.0  # far left: in range, outside the camera's field of view
    behind[:, 0] = 0.5
    assert len(detector.run(behind, calib=calib, image_shape=(375, 1242))) == 0
    with pytest.raises(ValueError, match="calib and image_shape"):
        detector.run(scene, calib=calib)


# ---- input contract and non-finite outputs (issue 13) -----------------------------------------


def test_intensity_outside_0_1_is_clamped_and_counted(detector, scene, scene_result):
    assert scene[:, 3].min() >= 0 and scene[:, 3].max() <= 1 and scene_result.num_clamped == 0
    hi, lo = scene.copy(), scene.copy()
    hi[::3, 3] = 1e4  # rows clamped to 1 ...
    lo[::3, 3] = -1e30  # ... or to 0: the result is exactly the one of the clamped scan
    for bad, v in ((hi, 1.0), (lo, 0.0)):
        ref = scene.copy()
        ref[::3, 3] = v
        det = detector.run(bad)
        assert det.num_clamped == len(range(0, len(scene), 3)) and det.num_dropped == 0
        np.testing.assert_array_equal(det.boxes, detector.run(ref).boxes)
        assert det.to_dict()["num_clamped"] == det.num_clamped
    det = detector.run(np.where(np.arange(len(scene))[:, None] % 2 == 0, scene,
                                scene * [1, 1, 1, 1e30]).astype(np.float64))
    assert np.isfinite(det.boxes).all() and det.num_clamped > 0


def test_coordinates_beyond_10_km_are_dropped(detector, scene, scene_result):
    far = np.asarray([[1e4 + 1, 0, 0, 0.5], [10, 1, 3e38, 0.5], [10, -2e5, 0, 0.5]], np.float32)
    det = detector.run(np.concatenate([scene[:100], far, scene[100:]]))
    assert det.num_dropped == 3 and det.num_input == scene.shape[0] + 3
    np.testing.assert_array_equal(det.boxes, scene_result.boxes)
    edge = np.asarray([[1e4, 0, 0, 0.5], [10, 1, -1e4, 0.5]], np.float32)  # inclusive limit
    assert detector.run(np.concatenate([scene, edge])).num_dropped == 0


def test_non_finite_boxes_are_dropped_before_nms_and_counted(detector):
    rng = np.random.default_rng(4)
    boxes = np.zeros((50, 9), np.float32)
    boxes[:, :2] = rng.uniform(0, 60, (50, 2))
    boxes[:, 3:6] = rng.uniform(1, 4, (50, 3))
    scores = rng.uniform(0.5, 1.0, (50, len(detector.class_names))).astype(np.float32)
    boxes[3, 4], boxes[7, 0], boxes[9, 6] = np.inf, np.nan, -np.inf
    scores[11, 0] = np.nan
    scores[13] = 0.0  # below the threshold: not a candidate, not counted
    boxes[13, 3] = np.inf
    keep, s, labels, n_bad = detector._postprocess(boxes, scores)
    assert n_bad == 4 and not set(keep.tolist()) & {3, 7, 9, 11, 13}
    assert np.isfinite(boxes[keep]).all() and np.isfinite(s).all()


def test_decode_follows_the_artifacts_box_code(tmp_path, scene):
    """The runtime decodes with the artifact config's BoxCode: for the shipped direct pitch + roll
    code (det6d_car_sim, 32 columns) the boxes' pitch and roll are the regressed columns, as the
    plain numpy decoder gives them (not 0, not a width-inferred rule)."""
    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint

    from det6d_rt import Detector
    from det6d_rt import config as C
    from det6d_rt.box_coder import decode_boxes_numpy

    cfg = C.from_yaml(C.CONFIG_DIR / "det6d_car_sim.yaml")
    ckpt = write_random_checkpoint(tmp_path / "sim.pth", cfg.to_dict(), seed=2)
    det = Detector(export_artifact(ckpt, out=tmp_path / "sim.det6d", log=lambda s: None), 2)
    assert det.box_code.pitch == "direct" and det.box_code.roll == "direct"
    out, rec = det.run_with_intermediates(scene)
    codes = rec["head_reg_codes"]
    assert codes.shape[1] == 32
    want = decode_boxes_numpy(codes, rec["vote_xyz"], det.box_code)
    np.testing.assert_array_equal(rec["head_box_preds"][:, 6:], want[:, 6:])
    np.testing.assert_array_equal(rec["head_box_preds"][:, 7], codes[:, 30])
    np.testing.assert_array_equal(rec["head_box_preds"][:, 8], codes[:, 31])
    assert np.count_nonzero(out.boxes[:, 8]) == len(out) > 0


def test_num_threads_is_capped_at_the_hardware(artifact):
    from det6d_rt import Detector, _ext

    hw = _ext.hardware_threads()
    for n in (hw + 1, 1000, 2**63):
        with pytest.warns(RuntimeWarning, match=rf"num_threads: {n} requested, capped at the "
                          rf"{hw} hardware threads"):
            det = Detector(artifact, num_threads=n)
        assert det.num_threads == hw
    with pytest.raises(ValueError, match=r"num_threads: expected an integer >= 1, got 0"):
        Detector(artifact, num_threads=0)


@pytest.mark.parametrize("case", ["z_3e38", "intensity_1e4", "intensity_1e30"])
def test_issue_13_reproductions_on_kitti(detector, kitti_dir, case):
    from det6d_rt.data.kitti import read_velodyne

    p = read_velodyne(kitti_dir / "training" / "velodyne" / "000000.bin")
    n_rows = len(range(0, len(p), 10))
    if case == "z_3e38":
        p[::10, 2:4] = 3e38
    elif case == "intensity_1e4":
        p[:, 3] = 1e4
    else:
        p[::2, 3], p[1::2, 3] = 1e30, -1e30
    det = detector.run(p)
    assert np.isfinite(det.boxes).all() and np.isfinite(det.scores).all() and len(det) > 0
    assert det.num_dropped_boxes == 0
    if case == "z_3e38":
        assert det.num_dropped == n_rows and det.num_clamped == 0
    else:
        assert det.num_dropped == 0 and det.num_clamped == len(p)


def test_head_centre_terms_from_the_head_term_weights_equal_the_graph(artifact, scene):
    """The head's per-centre terms come from the xyz rows of the last SA layer's hoisted head
    terms (one C++ call), not from the head_pre graph (an onnxruntime run): the same weights, so
    the same boxes up to float32 rounding of the 3-term sums; without that dense block (older
    artifacts) the graph runs."""
    from det6d_rt import Detector

    a = Detector(artifact, num_threads=2)
    b = Detector(artifact, num_threads=2)
    head = a.pipeline.head.graphs.mlp
    assert head in a._wx and [w.shape[0] for w in a._wx[head]] == [3] * len(a.pipeline.head.scales)
    del b._wx[head]
    ran = {"a": [], "b": []}
    for key, d in (("a", a), ("b", b)):
        d._ort = (lambda real, log: lambda name, feeds: log.append(name) or real(name, feeds))(
            d._ort, ran[key])
    want, got = b.run(scene), a.run(scene)
    pre = a.pipeline.head.graphs.pre
    assert pre in ran["b"] and pre not in ran["a"], ran
    assert len(want) > 0 and len(got) == len(want)
    np.testing.assert_allclose(got.boxes, want.boxes, rtol=0, atol=1e-4)
    np.testing.assert_allclose(got.scores, want.scores, rtol=0, atol=1e-5)


def test_frames_hold_the_cpp_pool_and_release_it(artifact, scene, scene_result, monkeypatch):
    """hold_pool=True: the C++ ops of a frame run with the pool held (workers polling), every
    onnxruntime run with it released, and the hold is gone after the frame — also after a frame
    that raised. The default (hold_pool=False) holds nothing and gives the same result."""
    from det6d_rt import Detector, ops
    from det6d_rt.runtime import _kernels

    det = Detector(artifact, num_threads=2, hold_pool=True)
    seen = {"ort": [], "cpp": []}

    class Recording:
        def __init__(self, sess):
            self.sess = sess

        def run(self, outs, feeds):
            seen["ort"].append(ops.pool_holds())
            return self.sess.run(outs, feeds)

    real = _kernels.ball_query_multi

    def ball_query_multi(*a, **k):  # a C++ op every frame calls, on every ISA path
        seen["cpp"].append(ops.pool_holds())
        return real(*a, **k)

    monkeypatch.setattr(_kernels, "ball_query_multi", ball_query_multi)
    det._sessions = {k: Recording(v) for k, v in det._sessions.items()}
    assert det.hold_pool and ops.pool_holds() == 0
    r = det.run(scene)
    np.testing.assert_array_equal(r.boxes, scene_result.boxes)
    assert ops.pool_holds() == 0
    assert seen["ort"] and set(seen["ort"]) == {0}  # the random artifact runs some graphs in ORT
    assert seen["cpp"] and set(seen["cpp"]) == {1}
    with pytest.raises(ValueError):
        det.run(np.zeros((5, 3), np.float32))
    assert ops.pool_holds() == 0
    plain = Detector(artifact, num_threads=2)
    assert not plain.hold_pool
    seen["cpp"] = []
    np.testing.assert_array_equal(plain.run(scene).boxes, scene_result.boxes)
    assert seen["cpp"] and set(seen["cpp"]) == {0}
