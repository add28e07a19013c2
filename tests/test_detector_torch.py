"""Detector vs our PyTorch model (det6d_rt.model) on real KITTI frames, end to end and stage by
stage."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")

from conftest import load_kitti_scan  # noqa: E402


def _check(results):
    bad = [r for r in results if not r[3]]
    assert not bad, bad
    names = [r[0] for r in results]
    assert "final kept set" in names, "sampled indices differed end to end; detections not compared"
    assert "head_reg_codes" in names


def test_random_weights_kitti_000001(kitti_dir, tmp_path):
    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint
    from det6d_export.verify import compare_with_model

    ckpt = write_random_checkpoint(tmp_path / "random.pth", seed=11)
    art = export_artifact(ckpt, out=tmp_path / "art", log=lambda s: None)
    _check(compare_with_model(art, ckpt, None, load_kitti_scan(kitti_dir, "000001"), log=print))


def test_case_a_weights_kitti_000002(kitti_dir, case_a_dir, tmp_path):
    from det6d_export.exporter import export_artifact
    from det6d_export.verify import compare_with_model

    ckpt, cfg = case_a_dir / "checkpoint_seed1.pth", case_a_dir / "det6d_car_reconstructed.yaml"
    art = export_artifact(ckpt, cfg, tmp_path / "art", log=lambda s: None)
    _check(compare_with_model(art, ckpt, cfg, load_kitti_scan(kitti_dir, "000002"), log=print))


def test_preprocessing_matches_model(kitti_dir, tmp_path):
    """The Detector feeds the network exactly the cloud det6d_rt.model.prepare_points makes."""
    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint

    from det6d_rt import Detector
    from det6d_rt import model as tm

    ckpt = write_random_checkpoint(tmp_path / "r.pth", seed=1)
    det = Detector(export_artifact(ckpt, out=tmp_path / "a", log=lambda s: None), num_threads=2)
    scan = load_kitti_scan(kitti_dir, "000003")
    _, rec = det.run_with_intermediates(scan)
    want = tm.prepare_points(tm.load_model(ckpt), scan, seed=det.seed)
    np.testing.assert_array_equal(rec["input_points"], want)


@pytest.mark.parametrize("name", ["3dssd_sasa_car", "3dssd_car"])
def test_variants_match_model(kitti_dir, tmp_path, name):
    """The 3DSSD+SASA and plain 3DSSD (F-FPS, no confidence, 30-column box code) variants."""
    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint
    from det6d_export.verify import compare_with_model

    from det6d_rt import config as cfgmod

    ckpt = write_random_checkpoint(tmp_path / "r.pth", cfgmod.config_path(name), seed=2)
    art = export_artifact(ckpt, out=tmp_path / "art", log=lambda s: None)
    _check(compare_with_model(art, ckpt, None, load_kitti_scan(kitti_dir, "000004"), log=print))


def test_direct_pitch_and_roll_code_matches_model(kitti_dir, tmp_path):
    """Our box-code extension (direct pitch + a regressed roll column, 32 columns like the
    official ground-aware code): the Detector decodes roll like the torch model."""
    import yaml

    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint
    from det6d_export.verify import compare_with_model

    from det6d_rt import Detector
    from det6d_rt import config as cfgmod

    d = cfgmod.default_config("det6d_car").to_dict()
    d["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"].update(
        ground_aware=False, roll="direct")
    cfg = tmp_path / "roll.yaml"
    cfg.write_text(yaml.safe_dump(d, sort_keys=False))
    ckpt = write_random_checkpoint(tmp_path / "r.pth", cfg, seed=3)
    art = export_artifact(ckpt, out=tmp_path / "art", log=lambda s: None)
    scan = load_kitti_scan(kitti_dir, "000004")
    _check(compare_with_model(art, ckpt, None, scan, log=print))
    res = Detector(art, num_threads=2).run(scan)
    assert len(res) and np.any(res.boxes[:, 8] != 0) and np.any(res.boxes[:, 7] != 0)
