"""Corrupted artifacts, bad checkpoints and bad evaluation inputs: each gives one clear error that
names the file and the field / tensor / line, and nothing half-made is left on disk (issue 13).

Random-weight checkpoints only (no shared data); the export cases need torch + onnx.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import child_env

ENV = child_env()


# ---- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_ckpt(tmp_path_factory):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from det6d_export.random_checkpoint import write_random_checkpoint

    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pth", seed=11)


@pytest.fixture(scope="module")
def artifact(random_ckpt, tmp_path_factory):
    from det6d_export.exporter import export_artifact

    return export_artifact(
        random_ckpt, out=tmp_path_factory.mktemp("art") / "a.det6d", log=lambda s: None
    )


def _copy(artifact, tmp_path, name="copy") -> Path:
    dst = tmp_path / name
    shutil.copytree(artifact, dst)
    return dst


def _edit_manifest(artifact, tmp_path, edit) -> Path:
    dst = _copy(artifact, tmp_path)
    man = json.loads((dst / "manifest.json").read_text())
    edit(man)
    (dst / "manifest.json").write_text(json.dumps(man))
    return dst


def _bad_ckpt(random_ckpt, tmp_path, edit, name="bad.pth") -> Path:
    import torch

    obj = torch.load(str(random_ckpt), map_location="cpu", weights_only=True)
    edit(obj)
    path = tmp_path / name
    torch.save(obj, str(path))
    return path


# ---- artifact: the manifest's pipeline and config ------------------------------------------------

_SCHEMA = "the pipeline must be the plan det6d-export derives from field 'config'"


def _sa(m):
    return m["config"]["MODEL"]["BACKBONE_3D"]["SA_CONFIG"]


def _coder(m):
    return m["config"]["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]


INVERTED = [70.4, 40.0, 1.0, 0.0, -40.0, -3.0]


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda m: m["pipeline"]["box_coder"].update(angle_bin_num=13),
            r"field 'pipeline\.box_coder\.angle_bin_num' is 13, the manifest's config gives 12",
        ),
        (
            lambda m: m["pipeline"].update(weight_gamma=-1),
            r"field 'pipeline\.weight_gamma' is -1, the manifest's config gives 1\.0",
        ),
        (
            lambda m: (m["pipeline"].update(weight_gamma=-1), _sa(m).update(WEIGHT_GAMMA=-1)),
            r"field 'config\.MODEL\.BACKBONE_3D\.SA_CONFIG\.WEIGHT_GAMMA': must be > 0, got -1",
        ),
        (
            lambda m: m["pipeline"]["post_processing"].update(score_thresh=float("nan")),
            r"field 'pipeline\.post_processing\.score_thresh' is nan",
        ),
        (
            lambda m: m["config"]["MODEL"]["POST_PROCESSING"].update(SCORE_THRESH=float("nan")),
            r"field 'config\.MODEL\.POST_PROCESSING\.SCORE_THRESH': expected a finite number",
        ),
        (
            lambda m: m["pipeline"].update(point_cloud_range=INVERTED),
            r"field 'pipeline\.point_cloud_range\[0\]' is 70\.4",
        ),
        (
            lambda m: (
                m["pipeline"].update(point_cloud_range=INVERTED),
                m["config"]["DATA_CONFIG"].update(POINT_CLOUD_RANGE=INVERTED),
            ),
            r"field 'config\.DATA_CONFIG\.POINT_CLOUD_RANGE': min must be < max on axis 0",
        ),
        (
            lambda m: m["pipeline"]["sa_layers"][1]["samplers"][0].update(method="bogus"),
            r"field 'pipeline\.sa_layers\[1\]\.samplers\[0\]\.method' is 'bogus'",
        ),
        (
            lambda m: m["pipeline"]["sa_layers"][0].pop("samplers"),
            r"field 'pipeline\.sa_layers\[0\]\.samplers' is missing",
        ),
        (
            lambda m: m["pipeline"].update(class_names=[]),
            r"field 'pipeline\.class_names' has 0 entries, the config gives 1",
        ),
        (
            lambda m: (m["pipeline"].update(class_names=[]), m["config"].update(CLASS_NAMES=[])),
            r"field 'config\.CLASS_NAMES': expected at least one class",
        ),
        (
            lambda m: m["pipeline"].update(num_points="16384"),
            r"field 'pipeline\.num_points' is '16384', the manifest's config gives 16384",
        ),
        (
            lambda m: m["pipeline"]["box_coder"].update(ground_aware=1),
            r"field 'pipeline\.box_coder\.ground_aware' is 1, the manifest's config gives True",
        ),
        (
            lambda m: m["pipeline"].update(extra=1),
            r"field 'pipeline\.extra' is not a field of this schema",
        ),
        (lambda m: m.pop("config"), r"field 'config' is missing"),
        (
            lambda m: m["config"]["MODEL"].update(BOGUS=1),
            r"field 'config\.MODEL\.BOGUS': unknown key",
        ),
    ],
)
def test_pipeline_is_checked_against_the_config(artifact, tmp_path, edit, match):
    from det6d_rt.runtime import ArtifactError, load_manifest

    dst = _edit_manifest(artifact, tmp_path, edit)
    with pytest.raises(ArtifactError, match=match) as e:
        load_manifest(dst)
    assert str(dst / "manifest.json") in str(e.value)
    if "'pipeline." in match:
        assert _SCHEMA in str(e.value)


def test_detector_refuses_an_edited_pipeline(artifact, tmp_path):
    """Detector reads the manifest through load_manifest: the same error reaches the user."""
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    dst = _edit_manifest(
        artifact, tmp_path, lambda m: m["pipeline"]["box_coder"].update(angle_bin_num=13)
    )
    with pytest.raises(ArtifactError, match=r"pipeline\.box_coder\.angle_bin_num"):
        Detector(dst, num_threads=1)


def test_graph_width_disagreeing_with_a_consistent_config(artifact, tmp_path):
    """Config and pipeline both edited to 13 bins (so they agree) while the graph emits the 12-bin
    code: check_graph_widths names the output, its width and the config key."""
    import onnxruntime as ort

    from det6d_rt.runtime.artifact import ArtifactError, check_graph_widths, load_manifest

    def edit(m):
        _coder(m).update(angle_bin_num=13)
        m["pipeline"]["box_coder"].update(angle_bin_num=13)

    dst = _edit_manifest(artifact, tmp_path, edit)
    man = load_manifest(dst)  # config and pipeline agree
    sess = {"head_post": ort.InferenceSession(str(dst / "head_post.onnx"))}
    with pytest.raises(
        ArtifactError,
        match=r"head_post\.onnx: output 'reg_codes' of graph 'head_post' has 32 columns, "
        r"expected 34 \(code_size 34 of field 'config\.MODEL\.POINT_HEAD\.TARGET_CONFIG",
    ):
        check_graph_widths(man, sess)
    check_graph_widths(load_manifest(artifact), sess)  # the untouched artifact passes


def test_deeply_nested_manifest(artifact, tmp_path):
    from det6d_rt.runtime import ArtifactError, load_manifest

    dst = _copy(artifact, tmp_path)
    (dst / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ArtifactError, match=r"manifest\.json: not a det6d_rt manifest \(JSON nest"):
        load_manifest(dst)


def test_checkpoint_given_instead_of_an_artifact(random_ckpt):
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    with pytest.raises(ArtifactError) as e:
        Detector(random_ckpt)
    msg = str(e.value)
    assert "random.pth: this is a PyTorch checkpoint, not a det6d_rt artifact" in msg
    assert f"det6d-export {random_ckpt}" in msg and "not valid JSON" not in msg


def _rewrite_weights(dst: Path, edit) -> None:
    from det6d_rt.runtime.artifact import sha256_file

    f = dst / "mlp_weights.npz"
    with np.load(f) as z:
        arrays = {k: z[k].copy() for k in z.files}
    edit(arrays)
    np.savez(f, **arrays)
    man = json.loads((dst / "manifest.json").read_text())
    man["mlp_weights"]["sha256"] = sha256_file(f)  # a consistent file: only the values are bad
    (dst / "manifest.json").write_text(json.dumps(man))


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda a: a["sa1_mlp.s0.l0.wt"].__setitem__((3, 5), np.nan),
            r"mlp_weights\.npz: array 'sa1_mlp\.s0\.l0\.wt': expected finite values, got 1 "
            r"NaN/Inf \(first at \(3, 5\)",
        ),
        (
            lambda a: a["head_mlp.s1.l1.b"].__setitem__(0, np.inf),
            r"mlp_weights\.npz: array 'head_mlp\.s1\.l1\.b': expected finite values",
        ),
        (
            lambda a: a.update({"sa0_mlp.s0.wx": np.zeros((3, 16), np.int32)}),
            r"mlp_weights\.npz: array 'sa0_mlp\.s0\.wx': expected a 1-D or 2-D float32 array, "
            r"got dtype int32",
        ),
    ],
)
def test_bad_values_in_mlp_weights(artifact, tmp_path, edit, match):
    from det6d_rt import Detector
    from det6d_rt.runtime import ArtifactError

    dst = _copy(artifact, tmp_path)
    _rewrite_weights(dst, edit)
    with pytest.raises(ArtifactError, match=match):
        Detector(dst, num_threads=1)


def test_mlp_weights_not_an_npz(artifact, tmp_path):
    from det6d_rt.runtime import ArtifactError, load_manifest

    dst = _copy(artifact, tmp_path)
    (dst / "mlp_weights.npz").write_bytes(b"garbage")
    with pytest.raises(ArtifactError, match=r"mlp_weights\.npz: cannot read the MLP weights"):
        load_manifest(dst, verify_checksums=False)


# ---- checkpoints ---------------------------------------------------------------------------------

NAN_KEY = "backbone_3d.SA_modules.1.mlps.0.0.weight"
VAR_KEY = "point_head.shared_fc_layer.1.running_var"
SHAPE_KEY = "backbone_3d.SA_modules.0.mlps.0.0.weight"


def _set_nan(obj):
    obj["model_state"][NAN_KEY][2, 1] = float("nan")


def _set_negative_var(obj):
    obj["model_state"][VAR_KEY][7] = -0.5


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            _set_nan,
            rf"checkpoint tensor '{NAN_KEY}': expected finite values, got 1 NaN/Inf .*first at "
            r"\(2, 1, 0, 0\)",
        ),
        (
            _set_negative_var,
            rf"checkpoint tensor '{VAR_KEY}': expected a variance >= 0, got -0\.5 at index 7",
        ),
        (
            lambda o: o["model_state"]["point_head.cls_layers.1.weight"].fill_(3e38)
            if o["model_state"]["point_head.cls_layers.1.running_var"].fill_(0) is not None
            else None,
            r"'point_head\.cls_layers\.0' folded with its BatchNorm gives weights that are not "
            r"finite in float32",
        ),
        (
            lambda o: o.update(model_state=list(o["model_state"].values())),
            r"bad\.pth: field 'model_state' is a list, expected a state dict",
        ),
        (
            lambda o: o["model_state"].update(extra="text"),
            r"bad\.pth: field 'model_state' entry 'extra' is a str, expected a tensor",
        ),
        (
            lambda o: o.update(det6d_config=[1, 2]),
            r"bad\.pth: field 'det6d_config' must be a config dict, got list",
        ),
        (
            lambda o: o["model_state"].update(
                {SHAPE_KEY: o["model_state"][SHAPE_KEY][:15].clone()}),
            rf"bad\.pth \(config: .*\): checkpoint tensor '{SHAPE_KEY}' has shape \(15, 4, 1, 1\), "
            r"the config's model expects \(16, 4, 1, 1\)",
        ),
        (
            lambda o: o["model_state"].pop("point_head.reg_layers.3.bias"),
            r"checkpoint tensor 'point_head\.reg_layers\.3\.bias' is missing",
        ),
    ],
)
def test_bad_checkpoint_is_refused_before_writing(random_ckpt, tmp_path, edit, match):
    from det6d_export.exporter import export_artifact

    bad = _bad_ckpt(random_ckpt, tmp_path, edit)
    out = tmp_path / "out.det6d"
    with pytest.raises(ValueError, match=match):
        export_artifact(bad, out=out, log=lambda s: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pth"]  # no artifact, no temp folder


def test_model_loader_refuses_model_state_list(random_ckpt, tmp_path):
    pytest.importorskip("torch")
    from det6d_rt.model.checkpoint import CheckpointError, read_checkpoint

    bad = _bad_ckpt(
        random_ckpt, tmp_path, lambda o: o.update(model_state=list(o["model_state"].values()))
    )
    with pytest.raises(CheckpointError, match=r"field 'model_state' is a list"):
        read_checkpoint(bad)


def test_cli_nan_checkpoint_exit_1_even_without_verification(random_ckpt, tmp_path, capsys):
    from det6d_export.cli import main

    bad = _bad_ckpt(random_ckpt, tmp_path, _set_nan)
    out = tmp_path / "out.det6d"
    assert main([str(bad), "-o", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and NAN_KEY in err[0] and "nothing was exported" in err[0]
    # --no-verify used to exit 0 with the NaN artifact in place; the console script, end to end:
    r = subprocess.run(
        [sys.executable, "-m", "det6d_export", str(bad), "-o", str(out), "--quiet", "--no-verify"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 1, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert NAN_KEY in r.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.pth"]


def test_failed_verification_leaves_no_artifact_and_keeps_the_old_one(
    random_ckpt, artifact, tmp_path
):
    from det6d_export.exporter import VerificationFailed, export_artifact

    out = _copy(artifact, tmp_path, "model.det6d")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(VerificationFailed, match=r"verification failed .*nothing was written"):
        export_artifact(random_ckpt, out=out, log=lambda s: None, verify=lambda d: False)

    def boom(folder):
        assert folder.parent == out.parent and folder.name.startswith(".model.det6d.tmp-")
        assert (folder / "manifest.json").is_file()  # verification sees the complete artifact
        raise RuntimeError("onnxruntime exploded")

    with pytest.raises(VerificationFailed, match=r"could not run \(RuntimeError: onnxruntime"):
        export_artifact(random_ckpt, out=out, log=lambda s: None, verify=boom)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.det6d"]  # no temp folders
    # a passing verification replaces it
    seen = []
    export_artifact(random_ckpt, out=out, log=lambda s: None, verify=lambda d: seen.append(d) or 1)
    assert seen and not seen[0].exists() and (out / "manifest.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.det6d"]


def test_cli_exit_3_when_verification_fails(random_ckpt, tmp_path, monkeypatch, capsys):
    import det6d_export.verify as V
    from det6d_export.cli import main

    monkeypatch.setattr(V, "verify_artifact", lambda *a, **k: False)
    out = tmp_path / "v.det6d"
    assert main([str(random_ckpt), "-o", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "verification failed" in err[0] and str(out) in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []

    def raises(*a, **k):
        raise ValueError("points: expected finite values")

    monkeypatch.setattr(V, "verify_artifact", raises)
    assert main([str(random_ckpt), "-o", str(out), "--quiet"]) == 3
    assert "could not run (ValueError: points" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_out_folder_that_is_not_an_artifact_is_not_overwritten(random_ckpt, tmp_path):
    from det6d_export.exporter import export_artifact

    out = tmp_path / "photos"
    out.mkdir()
    (out / "keep.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"photos: exists and is not a det6d_rt artifact"):
        export_artifact(random_ckpt, out=out, log=lambda s: None)
    assert [p.name for p in out.iterdir()] == ["keep.jpg"]


# ---- evaluation inputs ---------------------------------------------------------------------------

GT_LINE = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"
DT_LINE = GT_LINE + " 0.9"


def _eval_dirs(tmp_path, gt_lines, dt_lines):
    gt, dt = tmp_path / "gt", tmp_path / "dt"
    gt.mkdir()
    dt.mkdir()
    for i, (g, d) in enumerate(zip(gt_lines, dt_lines)):
        (gt / f"{i:06d}.txt").write_text(g + "\n")
        if d is not None:
            (dt / f"{i:06d}.txt").write_text(d + "\n")
    return gt, dt


def _cli_error(capsys, argv) -> str:
    from det6d_rt.cli_eval import main_eval

    with pytest.raises(SystemExit) as e:
        main_eval(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


def _replace_field(line: str, index: int, value: str) -> str:
    f = line.split()
    f[index] = value
    return " ".join(f)


@pytest.mark.parametrize(
    "which, line, match",
    [
        ("gt", _replace_field(GT_LINE, 12, "nan"), r"gt/000001\.txt: line 1: field 'y': expected"),
        ("gt", _replace_field(GT_LINE, 8, "-1.65"), r"gt/000001\.txt: line 1: field 'height': .*0"),
        ("gt", _replace_field(GT_LINE, 2, "1.7"), r"gt/000001\.txt: line 1: field 'occluded'"),
        ("gt", _replace_field(GT_LINE, 1, "1.5"), r"gt/000001\.txt: line 1: field 'truncated': "),
        ("dt", _replace_field(DT_LINE, 15, "inf"), r"dt/000001\.txt: line 1: field 'score': "),
        ("dt", _replace_field(DT_LINE, 10, "-3.64"), r"dt/000001\.txt: line 1: field 'length'"),
        # a detection written without a 2D box: the error names the result file, not dt[1]
        (
            "dt",
            _replace_field(_replace_field(DT_LINE, 6, "0"), 4, "0"),
            r"dt/000001\.txt: 1 detection\(s\) without a 2D box",
        ),
    ],
)
def test_eval_bad_line_names_the_file(tmp_path, capsys, which, line, match):
    lines = {"gt": [GT_LINE, GT_LINE], "dt": [DT_LINE, DT_LINE]}
    lines[which][1] = line
    gt, dt = _eval_dirs(tmp_path, lines["gt"], lines["dt"])
    err = _cli_error(capsys, [str(gt), str(dt), "--quiet", "--no-9dof"])
    assert len(__import__("re").findall(match, err)) == 1, err
    assert "dt[1]" not in err and "Traceback" not in err


def test_eval_non_utf8_label(tmp_path, capsys):
    gt, dt = _eval_dirs(tmp_path, [GT_LINE, GT_LINE], [DT_LINE, None])
    (gt / "000001.txt").write_bytes(b"Car \xff\xfe 0 -1.58\n")
    err = _cli_error(capsys, [str(gt), str(dt), "--quiet"])
    assert "gt/000001.txt: not a KITTI text file (byte 4 is not UTF-8 text" in err


def test_eval_nan_in_ground_truth_api_names_the_frame():
    from det6d_rt.data.kitti import parse_label_lines
    from det6d_rt.eval import evaluate

    g = parse_label_lines([GT_LINE])
    g["location"][0, 2] = np.nan
    with pytest.raises(ValueError, match=r"labels/7\.txt: location: expected finite values"):
        evaluate([g], [parse_label_lines([DT_LINE])], classes=["Car"], metrics=["bev"],
                 sources=(["labels/7.txt"], ["results/7.txt"]))


def test_eval_empty_split_is_an_error(tmp_path, capsys):
    gt, dt = _eval_dirs(tmp_path, [GT_LINE], [DT_LINE])
    split = tmp_path / "val.txt"
    split.write_text("\n\n")
    err = _cli_error(capsys, [str(gt), str(dt), "--split", str(split), "--quiet"])
    assert "val.txt: the split lists no frame ids; nothing to evaluate" in err
    empty, no_dt = tmp_path / "none", tmp_path / "no_dt"
    empty.mkdir()
    no_dt.mkdir()
    err = _cli_error(capsys, [str(empty), str(no_dt), "--quiet"])
    assert "none: no ground-truth *.txt files; nothing to evaluate" in err


def _calibration():
    from det6d_rt.data.calib import Calibration

    p2 = np.array([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.003]])
    r0 = np.eye(3)
    v2c = np.array([[0.0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]])
    return Calibration(p2, r0, v2c)


def _boxes_inside_and_outside():
    # LiDAR boxes: 20 m ahead (in image), 10 m behind (not), far left beside the car (not), and one
    # whose yaw is 3 turns away from the first (same box: KITTI angles must come out wrapped).
    b = np.array(
        [
            [20, 0, -1, 4, 1.8, 1.5, 0.3, -0.1, 0.05],
            [-10, 0, -1, 4, 1.8, 1.5, 0, 0, 0],
            [2, 30, -1, 4, 1.8, 1.5, 0, 0, 0],
            [20, 0, -1, 4, 1.8, 1.5, 0.3 - 6 * np.pi, -0.1, 0.05],
        ]
    )
    return b


def test_result_lines_leave_out_boxes_outside_the_image_and_wrap_angles():
    from det6d_rt.data import in_image, result_lines
    from det6d_rt.data.kitti import parse_label_lines

    calib, b = _calibration(), _boxes_inside_and_outside()
    assert in_image(b, calib, (375, 1242)).tolist() == [True, False, False, True]
    lines = result_lines(b, np.array([0.9, 0.8, 0.7, 0.6]), "Car", calib, image_shape=(375, 1242))
    assert len(lines) == 2
    a = parse_label_lines(lines)
    assert (a["bbox"][:, 2] > a["bbox"][:, 0]).all() and (a["bbox"][:, 3] > a["bbox"][:, 1]).all()
    for key in ("rotation_y", "alpha"):
        assert (np.abs(a[key]) <= math.pi).all(), (key, a[key])
        assert a[key][0] == pytest.approx(a[key][1], abs=1e-3)
    assert a["pitch"][0] == pytest.approx(-0.1) and a["roll"][0] == pytest.approx(0.05)
    assert len(result_lines(b, np.ones(4), "Car", calib)) == 4  # no image shape: nothing dropped


def test_eval_calib_leaves_out_detections_outside_the_image(tmp_path, capsys):
    """Detections written without a 2D box are projected with --calib; the ones that still have
    none lie outside image 2 and are left out with a note (as the KITTI evaluation ignores them),
    instead of the error that suggested --calib although it was passed."""
    from det6d_rt.cli_eval import main_eval
    from det6d_rt.data.kitti import format_label_lines, lidar_boxes_to_anno

    calib, b = _calibration(), _boxes_inside_and_outside()[:3]
    gt_anno = lidar_boxes_to_anno(b[:1], calib, "Car", image_shape=(375, 1242))
    dt_anno = lidar_boxes_to_anno(b, calib, "Car", np.array([0.9, 0.8, 0.7]))
    dt_anno["bbox"][:] = 0  # no 2D boxes: det6d-eval --calib projects them
    gt, dt, cal = tmp_path / "gt", tmp_path / "dt", tmp_path / "calib"
    for d in (gt, dt, cal):
        d.mkdir()
    (gt / "000000.txt").write_text("\n".join(format_label_lines(gt_anno, with_pose=True)) + "\n")
    (dt / "000000.txt").write_text(
        "\n".join(format_label_lines(dt_anno, with_score=True, with_pose=True)) + "\n"
    )
    err = _cli_error(capsys, [str(gt), str(dt), "--quiet", "--no-9dof"])
    assert "without a 2D box" in err and "--calib" in err  # the hint, when --calib is absent
    err = _cli_error(capsys, [str(gt), str(dt), "--calib", str(cal), "--quiet"])
    assert "calib/000000.txt: cannot read the calibration" in err
    (cal / "000000.txt").write_text(calib.to_text())
    (tmp_path / "image_2").mkdir()  # det6d-eval reads the image size from the PNG header
    ihdr = b"\x00\x00\x00\rIHDR" + (1242).to_bytes(4, "big") + (375).to_bytes(4, "big")
    (tmp_path / "image_2" / "000000.png").write_bytes(b"\x89PNG\r\n\x1a\n" + ihdr + b"\0" * 9)
    assert main_eval([str(gt), str(dt), "--calib", str(cal), "--quiet", "--no-9dof"]) == 0
    out = capsys.readouterr()
    assert "note: 2 detection(s) project outside image 2 (e.g. in " in out.err
    assert str(dt / "000000.txt") in out.err
    # the same table as for a result file holding the in-image detection alone
    only = tmp_path / "only"
    only.mkdir()
    one = lidar_boxes_to_anno(b[:1], calib, "Car", np.array([0.9]), image_shape=(375, 1242))
    (only / "000000.txt").write_text(
        "\n".join(format_label_lines(one, with_score=True, with_pose=True)) + "\n"
    )
    assert main_eval([str(gt), str(only), "--quiet", "--no-9dof"]) == 0
    assert capsys.readouterr().out == out.out


def test_eval_table_rows_are_aligned():
    from det6d_rt.data.kitti import parse_label_lines
    from det6d_rt.eval import evaluate, format_table, full_pose_iou_available

    if not full_pose_iou_available():
        pytest.skip("compiled iou_3d not available")
    g, d = parse_label_lines([GT_LINE]), parse_label_lines([DT_LINE])
    res = evaluate([g], [d], classes=["Car"])
    table = format_table(res).splitlines()
    start = next(i for i, l in enumerate(table) if "measure" in l)
    rows = [l for l in table[start:] if "|" in l]
    assert any("9-DoF (l)" in l for l in rows) and any("AOS (l)" in l for l in rows)
    assert len({len(l) for l in rows}) == 1, rows  # header and every row the same width
    assert len({l.index("|") for l in rows}) == 1


# ---- a new user's first hour: the command lines -----------------------------------------------


def test_info_prints_versions_cpu_simd_threads(capsys):
    import onnxruntime

    from det6d_rt import _ext
    from det6d_rt.cli import main

    assert main(["info"]) == 0
    out = dict(l.split(None, 1) for l in capsys.readouterr().out.strip().splitlines())
    assert out["onnxruntime"].startswith(onnxruntime.__version__)
    assert out["numpy"] == np.__version__
    assert f"FPS {_ext._fps_vector_width()} lanes" in out["simd"] and "fused MLP" in out["simd"]
    assert out["threads"].startswith(f"{_ext.hardware_threads()} hardware")
    assert (f"int8 kernel: {_ext.mlp_int8_path()}, bf16 kernel: {_ext.mlp_bf16_path()}"
            in out["precision"])
    assert out["cpu"] and out["det6d_rt"].startswith(__import__("det6d_rt").__version__)


def test_closed_pipe_ends_quietly():
    """``det6d-rt info | head -0``: the reader is gone before the output is flushed."""
    with subprocess.Popen(
        [sys.executable, "-m", "det6d_rt.cli", "info"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    ) as p:
        p.stdout.close()
        err = p.stderr.read().decode()
        assert p.wait(timeout=120) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_help_texts(capsys):
    from det6d_rt.runtime.__main__ import main as run_main
    from det6d_rt.sim.cli import main as sim_main

    for fn, phrases in (
        (sim_main, ("number of frames", "seed of the random worlds", "ground of the worlds")),
        (run_main, ("artifact directory written by det6d-export", "KITTI velodyne .bin",
                    "thread budget", "median latency", "detections to print")),
    ):
        with pytest.raises(SystemExit) as e:
            fn(["--help"])
        assert e.value.code == 0
        text = " ".join(capsys.readouterr().out.split())
        for ph in phrases:
            assert ph in text, (fn.__module__, ph)


def test_missing_optional_packages_are_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    from det6d_rt.data.sloped_kitti import main as sloped_main
    from det6d_rt.sim.cli import main as sim_main

    monkeypatch.setitem(sys.modules, "open3d", None)
    out = tmp_path / "sim"
    assert sim_main([str(out), "--frames", "2", "--quiet"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        'det6d-sim: det6d-sim (ray casting) needs open3d, which is not installed: pip install '
        '".[sim]" (from a det6d_rt checkout)'
    ]
    assert not out.exists()
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(SystemExit) as e:
        sloped_main([str(tmp_path / "src"), str(tmp_path / "sloped"), "--preview", "p.png"])
    assert e.value.code == 2
    assert '--preview needs matplotlib, which is not installed: pip install ".[viz]"' in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "sloped").exists()


def test_runtime_cli_bad_scan_is_one_line(artifact, tmp_path, capsys):
    from det6d_rt.runtime.__main__ import main

    bad = tmp_path / "scan.bin"
    bad.write_bytes(b"\0" * 6)
    assert main([str(artifact), str(bad), "--repeats", "1"]) == 1
    assert "scan.bin: " in capsys.readouterr().err
    three = tmp_path / "three.npy"
    np.save(three, np.zeros((10, 3), np.float32))
    assert main([str(artifact), str(three), "--repeats", "1"]) == 1
    assert "three.npy: points: expected shape (N, 4)" in capsys.readouterr().err
