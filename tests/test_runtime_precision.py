"""Detector(precision=...): the int8 and bf16 modes of the shipped model against its fp32 run, the
calibration file (det6d_rt.runtime.quantize, det6d-rt calibrate) and every refusal."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from det6d_rt import _ext, ops, zoo
from det6d_rt.runtime import ArtifactError

NAME = "det6d_car_sim"
pytestmark = pytest.mark.skipif(
    NAME not in zoo.list() or zoo.path(NAME).parent != zoo.PACKAGE_DIR,
    reason="the package ships no det6d_car_sim artifact",
)
FAST = ops.mlp_int8_path() != "portable"
# auto: int8 where it was measured faster (VNNI kernel, or AVX2 int8 against AVX2 fp32)
AUTO_INT8 = ops.mlp_int8_path() == "avx512-vnni" or (FAST and _ext.cpu_isa() == "avx2")
BF16 = ops.mlp_bf16_path() != "portable"  # bf16 runs on the AMX or the AVX512-BF16 kernel
AMX = ops.mlp_bf16_path() == "amx-bf16"  # auto picks bf16 on the AMX kernel
# The calibration runs the fp32 Detector (no ISA-specific code of its own): the DET6D_ISA=portable
# rerun of the suite, where every run is several times slower, leaves it to the default run.
needs_fast = pytest.mark.skipif(not FAST, reason="ISA-independent; run where the int8 kernel runs")


def _detector(artifact=NAME, precision="fp32", **kw):
    from det6d_rt import Detector

    if (precision == "int8" and not FAST) or (precision == "bf16" and not BF16):
        with pytest.warns(RuntimeWarning, match="running fp32"):
            return Detector(artifact, num_threads=2, precision=precision, **kw)
    return Detector(artifact, num_threads=2, precision=precision, **kw)


@pytest.fixture(scope="module")
def scene():
    from det6d_rt.sim.demo import load_demo_scene

    return load_demo_scene()


def _run(det, s):
    return det.run(s.points, calib=s.calib, image_shape=s.image_shape)


def test_int8_finds_the_same_cars_as_fp32(scene):
    from det6d_rt.demo import match_ground_truth

    ref = _run(_detector(), scene)
    det = _detector(precision="int8")
    got = _run(det, scene)
    assert det.precision == got.precision == ("int8" if FAST else "fp32")
    assert ref.precision == "fp32"
    if FAST:
        assert det.backends["head_mlp"] == "c++ fused int8"
    exp = json.loads((zoo.path(NAME) / "expected.json").read_text())["demo_scene"]
    cars = scene.gt_names == "Car"
    # fp32: the card's cars at its IoU; int8 (when it runs): its own entry of the card
    want8 = exp["int8"] if got.precision == "int8" else exp
    for res, e in ((ref, exp), (got, want8)):
        keep = res.scores >= exp["min_score"]
        m = match_ground_truth(res.boxes[keep], res.scores[keep], scene.gt_boxes[cars],
                               min_iou=e["min_iou_bev"])
        assert set(e["found"]) <= {int(j) for j in m[m >= 0]}
    # fp32's confident boxes find their int8 partners (most nearly unchanged) with close scores;
    # the partners may sit just under 0.3 (the score tolerance below: a 0.303 box scores 0.294)
    a, b = ref.scores >= 0.3, got.scores >= 0.3 - 0.05
    iou = ops.iou_bev(ref.boxes[a], got.boxes[b])
    assert iou.shape[0] > 0 and np.all(iou.max(axis=1) >= 0.5)
    assert np.median(iou.max(axis=1)) >= 0.9
    j = iou.argmax(axis=1)
    assert np.abs(ref.scores[a] - got.scores[b][j]).max() < 0.05


def test_int8_is_deterministic_and_differs_from_fp32(scene):
    if not FAST:
        pytest.skip("the int8 kernel needs AVX2 (DET6D_ISA=portable: fp32 runs)")
    det = _detector(precision="int8")
    r1, r2 = _run(det, scene), _run(det, scene)
    np.testing.assert_array_equal(r1.boxes, r2.boxes)
    np.testing.assert_array_equal(r1.scores, r2.scores)
    ref = _run(_detector(), scene)
    assert not np.array_equal(ref.scores[:5], r1.scores[:5])  # it is quantised


def test_bf16_finds_the_same_cars_as_fp32_with_nearly_the_same_boxes(scene):
    from det6d_rt.demo import match_ground_truth

    ref = _run(_detector(), scene)
    det = _detector(precision="bf16")
    got = _run(det, scene)
    assert det.precision == got.precision == ("bf16" if BF16 else "fp32")
    if not BF16:
        return  # the fp32 fallback: the fp32 tests cover it
    assert det.backends["head_mlp"] == "c++ fused bf16"
    exp = json.loads((zoo.path(NAME) / "expected.json").read_text())["demo_scene"]
    cars = scene.gt_names == "Car"
    keep = got.scores >= exp["min_score"]
    m = match_ground_truth(got.boxes[keep], got.scores[keep], scene.gt_boxes[cars],
                           min_iou=exp["min_iou_bev"])
    assert set(exp["found"]) <= {int(j) for j in m[m >= 0]}  # fp32's own bound, no entry of its own
    # bf16 keeps float32's range: every confident fp32 box has a close twin (measured on the Xeon:
    # kept-box IoU >= 0.93 on KITTI 000001, >= 0.99 on a simulated sloped scan)
    a, b = ref.scores >= 0.3, got.scores >= 0.3
    iou = ops.iou_bev(ref.boxes[a], got.boxes[b])
    assert iou.shape[0] > 0 and np.all(iou.max(axis=1) >= 0.8)
    assert np.median(iou.max(axis=1)) >= 0.97
    j = iou.argmax(axis=1)
    assert np.abs(ref.scores[a] - got.scores[b][j]).max() < 0.03
    assert not np.array_equal(ref.scores[:5], got.scores[:5])  # it is rounded
    r2 = _run(det, scene)
    np.testing.assert_array_equal(got.boxes, r2.boxes)


def test_auto_picks_the_fastest_mode_present(tmp_path):
    want = "bf16" if AMX else "int8" if AUTO_INT8 else "fp32"
    assert _detector(precision="auto").precision == want
    bare = tmp_path / "bare"
    shutil.copytree(zoo.path(NAME), bare, ignore=shutil.ignore_patterns("training"))
    (bare / "int8_calibration.json").unlink()
    # bf16 needs no calibration
    assert _detector(bare, precision="auto").precision == ("bf16" if AMX else "fp32")


def test_refusals_name_the_argument_or_the_file(tmp_path):
    from det6d_rt import Detector

    with pytest.raises(ValueError, match="fused_mlp"):
        Detector(NAME, precision="bf16", fused_mlp=set())
    with pytest.raises(ValueError, match="precision: expected one of"):
        Detector(NAME, precision="fp16")
    bare = tmp_path / "bare"
    shutil.copytree(zoo.path(NAME), bare, ignore=shutil.ignore_patterns("training"))
    cal = bare / "int8_calibration.json"
    rec = json.loads(cal.read_text())
    cal.unlink()
    with pytest.raises(ArtifactError, match="det6d-rt calibrate"):
        Detector(bare, precision="int8")
    other = dict(rec, weights_sha256="0" * 64)
    cal.write_text(json.dumps(other))
    with pytest.raises(ArtifactError, match="weights_sha256.*other weights"):
        Detector(bare, precision="int8")
    bad = json.loads(json.dumps(rec))
    bad["scales"]["sa2_mlp"][1][0] = -1.0
    cal.write_text(json.dumps(bad))
    with pytest.raises(ArtifactError, match=r"scales.sa2_mlp\[1\]"):
        Detector(bare, precision="auto")
    # the optional dense stages' scales (det6d-rt calibrate --dense-stages)
    bad = dict(json.loads(json.dumps(rec)), dense={"head_post": {"shared": [0.1]}})
    cal.write_text(json.dumps(bad))
    with pytest.raises(ArtifactError, match=r"dense.head_post.shared': expected 2"):
        Detector(bare, precision="int8")
    bad["dense"]["head_post"] = {"cls": [0.1]}
    cal.write_text(json.dumps(bad))
    with pytest.raises(ArtifactError, match=r"dense.head_post.cls': not an int8 block"):
        Detector(bare, precision="int8")
    # the shipped record: int8 for the dense blocks whose outputs reach no sampler
    assert {g: set(b) for g, b in rec["dense"].items()} == {
        "sa1_post": {"next"}, "sa2_post": {"agg", "head_pt"}, "head_post": {"shared"}}
    cal.write_text(json.dumps(rec))
    if FAST:
        # the other dense layers: bf16 where the bf16 kernel runs, else fp32; fp32 when told so
        det = Detector(bare, precision="int8")
        assert det.precision == "int8"
        assert det.backends["head_post"] == det.backends["sa2_post"] == "c++ dense int8"
        assert det.backends["sa1_post"] == "c++ dense int8"
        assert det.backends["sa0_post"] == ("c++ dense bf16" if BF16 else "c++ dense")
        # the hoisted terms: features quantised, the xyz channels an fp32 prefix
        for g, b in (("sa1_post", "next"), ("sa2_post", "head_pt")):
            packed = det._dense[g].blocks[b].packed
            assert isinstance(packed, _ext.PackedMlpInt8) and packed.fp32_prefix == 3
        head = det._dense["head_post"].blocks
        assert isinstance(head["shared"].packed, _ext.PackedMlpInt8)
        assert isinstance(head["reg"].packed, _ext.PackedMlpBf16 if BF16 else _ext.PackedMlp)
        assert isinstance(det._dense["sa2_post"].blocks["agg"].packed, _ext.PackedMlpInt8)
        assert isinstance(det._dense["sa1_post"].blocks["agg"].packed,
                          _ext.PackedMlpBf16 if BF16 else _ext.PackedMlp)
        assert isinstance(det._dense["sa0_post"].blocks["next"].packed,
                          _ext.PackedMlpBf16 if BF16 else _ext.PackedMlp)
        assert det._dense["sa0_pre"].blocks["pre"].packed.__class__ is _ext.PackedMlp
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(Detector, "DENSE_BF16_IN_INT8", False)
            det = Detector(bare, precision="int8")
            assert det.backends["sa0_post"] == "c++ dense"
            assert isinstance(det._dense["head_post"].blocks["reg"].packed, _ext.PackedMlp)
        # without the field: every dense layer in bf16 / fp32
        cal.write_text(json.dumps({k: v for k, v in rec.items() if k != "dense"}))
        det = Detector(bare, precision="int8")
        assert det.backends["head_post"] == ("c++ dense bf16" if BF16 else "c++ dense")
        cal.write_text(json.dumps(rec))
    if FAST:
        with pytest.raises(ValueError, match="fused_mlp"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                Detector(bare, precision="int8", fused_mlp=set())


@needs_fast
def test_calibrate_writes_a_file_the_detector_reads(tmp_path, scene):
    from det6d_rt.runtime.quantize import CALIBRATION_FILE, calibrate, write_calibration

    art = tmp_path / "art"
    shutil.copytree(zoo.path(NAME), art, ignore=shutil.ignore_patterns("training"))
    rec = calibrate(art, [(scene.points, scene.calib)], percentile=100.0, threads=2,
                    dense_stages=True)
    assert rec["scans"] == 1 and rec["act_max"] == 127
    assert set(rec["scales"]) == {"sa0_mlp", "sa1_mlp", "sa2_mlp", "head_mlp"}
    flat = [v for per in rec["scales"].values() for s in per for v in s]
    assert all(v > 0 for v in flat)
    # the dense stages' int8 blocks whose outputs reach no sampler: the last SA layer's
    # aggregation and head-point terms, SA layer 1's next-layer terms, the head's shared layers;
    # a scale per layer
    assert {g: {b: len(v) for b, v in blocks.items()} for g, blocks in rec["dense"].items()} == {
        "sa1_post": {"next": 1}, "sa2_post": {"agg": 1, "head_pt": 1}, "head_post": {"shared": 2}}
    # the hoisted terms' scales are their feature channels' (the xyz prefix, tens of metres,
    # would make them ~0.5)
    assert rec["dense"]["sa1_post"]["next"][0] < 0.2 and rec["dense"]["sa2_post"]["head_pt"][0] < 0.2
    write_calibration(art, rec)
    assert json.loads((art / CALIBRATION_FILE).read_text()) == rec
    det = _detector(art, precision="int8")
    assert len(_run(det, scene)) > 0
    assert {det.backends[g] for g in rec["dense"]} == {"c++ dense int8"}
    # without dense_stages: the same scales of the fused MLPs, no dense field (fp32 there)
    plain = calibrate(art, [(scene.points, scene.calib)], percentile=100.0, threads=2)
    assert plain["scales"] == rec["scales"] and "dense" not in plain
    with pytest.raises(ValueError, match="percentile"):
        calibrate(art, [(scene.points, scene.calib)], percentile=20)
    with pytest.raises(ValueError, match="at least one scan"):
        calibrate(art, [])


@needs_fast
def test_calibrate_cli(tmp_path, capsys):
    from det6d_rt.cli import main
    from det6d_rt.sim.demo import load_demo_scene

    s = load_demo_scene()
    data = tmp_path / "data"
    (data / "velodyne").mkdir(parents=True)
    s.points.astype(np.float32).tofile(data / "velodyne" / "000000.bin")
    art = tmp_path / "art"
    shutil.copytree(zoo.path(NAME), art, ignore=shutil.ignore_patterns("training"))
    assert main(["calibrate", str(art), str(data), "--frames", "1", "--threads", "2"]) == 0
    assert "22 activation scales of 4 graphs from 1 scans" in capsys.readouterr().out
    assert main(["calibrate", str(art), str(data), "--frames", "1", "--threads", "2",
                 "--dense-stages"]) == 0
    assert "22 activation scales of 4 graphs and 5 of 3 dense stages from 1 scans" in (
        capsys.readouterr().out)
    assert main(["calibrate", str(art), str(tmp_path / "none")]) == 1
    assert "no velodyne/*.bin" in capsys.readouterr().err
