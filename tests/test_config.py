"""Config parsing: the shipped variants, the round trip, the hash, and errors that name the key."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest

from det6d_rt import config as C


@pytest.fixture(scope="module")
def det6d_dict():
    return C.default_config("det6d_car").to_dict()


@pytest.mark.parametrize("name", C.CONFIG_NAMES)
def test_shipped_configs_parse_and_round_trip(name):
    cfg = C.default_config(name)
    again = C.from_dict(cfg.to_dict())
    assert again == cfg
    assert again.hash() == cfg.hash()
    assert C.from_yaml(cfg.to_yaml()) == cfg  # yaml text round trip too


def test_variant_facts():
    det6d, sasa, plain = (C.default_config(n) for n in C.CONFIG_NAMES)
    assert det6d.coder.code_size == 32
    assert sasa.coder.code_size == 30 and plain.coder.code_size == 30
    assert [s.method for s in det6d.samplers(1)] == ["s-fps", "d-fps"]
    assert [s.method for s in plain.samplers(2)] == ["f-fps", "d-fps"]
    assert not any(plain.has_confidence(i) for i in range(3))
    assert [det6d.has_confidence(i) for i in range(3)] == [True, True, False]
    assert len({det6d.hash(), sasa.hash(), plain.hash()}) == 3


def test_resolved_layout_matches_design():
    cfg = C.default_config("det6d_car")
    # DESIGN §1: SA3 samples S-FPS from SA2[0:512] and D-FPS from SA2[512:1024]
    assert [(s.method, s.start, s.stop, s.count) for s in cfg.samplers(2)] == [
        ("s-fps", 0, 512, 256), ("d-fps", 512, 1024, 256)]
    assert [(s.r_in, s.r_out, s.k) for s in cfg.scales(0)] == [
        (0.0, 0.2, 32), (0.2, 0.4, 32), (0.4, 0.8, 64)]
    assert [c.mlp_in for c in cfg.channels()] == [4, 67, 131]
    assert [c.pre_agg for c in cfg.channels()] == [128, 384, 768]
    assert cfg.channels()[0].confidence == (64, 32, 1)
    assert [(s.r_in, s.r_out, s.k, s.widths) for s in cfg.head_scales()] == [
        (0.0, 4.8, 48, (259, 256, 256, 512)), (0.0, 6.4, 64, (259, 256, 512, 1024))]
    hc = cfg.head_channels()
    assert hc["shared_fc"] == (1536, 512, 256) and hc["reg"] == (256, 128, 32) and hc["cls"] == (
        256, 128, 1)
    plan = cfg.plan()
    assert plan.layers[2].samplers == tuple(cfg.samplers(2))
    assert plan.head.scales == tuple(cfg.head_scales())
    assert plan.box_code.layout()["pitch_residual"] == (31, 32)
    assert plan.post.nms_thresh == 0.01 and plan.post.nms_pre_maxsize == 4096
    assert plan.post.nms_post_maxsize == 500 and plan.post.score_thresh == 0.1


def test_hash_changes_with_content(det6d_dict):
    d = copy.deepcopy(det6d_dict)
    d["MODEL"]["POST_PROCESSING"]["SCORE_THRESH"] = 0.2
    assert C.from_dict(d).hash() != C.from_dict(det6d_dict).hash()


def test_training_sections_kept_verbatim():
    cfg = C.default_config("3dssd_sasa_car")
    d = cfg.to_dict()
    assert d["MODEL"]["POINT_HEAD"]["LOSS_CONFIG"]["LOSS_SASA_CONFIG"]["layer_weights"] == [
        0.01, 0.1, 0]
    assert d["OPTIMIZATION"]["NUM_EPOCHS"] == 80
    assert cfg.num_points == 16384


def _mutate(d, path, value):
    d = copy.deepcopy(d)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is KeyError:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


SA = ("MODEL", "BACKBONE_3D", "SA_CONFIG")


@pytest.mark.parametrize(
    "path, value, message",
    [
        (SA + ("MLPS",), [[[16, 16, 32], [16, 16, 32], [32, 32, 64]],
                          [[64, 64, 128], [64, 64, 128]],
                          [[128, 128, 256], [128, 196, 256], [128, 256, 256]]],
         "MODEL.BACKBONE_3D.SA_CONFIG.MLPS[1]: expected 3 scales to match RADIUS, got 2"),
        (SA + ("NSAMPLE",), [[32, 32, 64], [32, 32, 64]],
         "MODEL.BACKBONE_3D.SA_CONFIG.NSAMPLE: expected 3 layers to match NPOINT_LIST, got 2"),
        (SA + ("NPOINTS",), [1], "MODEL.BACKBONE_3D.SA_CONFIG.NPOINTS: unknown key"),
        (SA + ("SAMPLE_METHOD_LIST",), [["d-fps"], ["x-fps", "d-fps"], ["s-fps", "d-fps"]],
         "MODEL.BACKBONE_3D.SA_CONFIG.SAMPLE_METHOD_LIST[1][0]: expected one of"),
        (SA + ("SAMPLE_METHOD_LIST",), [["s-fps"], ["s-fps", "d-fps"], ["s-fps", "d-fps"]],
         "SAMPLE_METHOD_LIST[0][0]: s-fps cannot be used in the first layer"),
        (SA + ("CONFIDENCE_MLPS",), [[32], [], []],
         "SAMPLE_METHOD_LIST[2][0]: s-fps needs confidence logits from layer 1"),
        (SA + ("SAMPLE_RANGE_LIST",),
         [[[0, 16384]], [[0, 4096], [0, 4096]], [[0, 512], [512, 2048]]],
         "SAMPLE_RANGE_LIST[2][1]: expected 0 <= start < stop <= 1024"),
        (SA + ("NPOINT_LIST",), [[4096], [512, 512], [256, 600]],
         "NPOINT_LIST[2][1]: expected 1..512"),
        (SA + ("RADIUS",), [[0.2, 0.4, 0.8], [0.4, 0.3, 1.6], [1.6, 3.2, 4.8]],
         "RADIUS[1][1]: radii must be increasing"),
        (SA + ("RADIUS",), [[0.2, 0.4, 0.8], [0.4, "a", 1.6], [1.6, 3.2, 4.8]],
         "MODEL.BACKBONE_3D.SA_CONFIG.RADIUS[1][1]: expected a number, got 'a'"),
        (SA + ("MLPS",), KeyError, "MODEL.BACKBONE_3D.SA_CONFIG.MLPS: required key is missing"),
        (("MODEL", "POINT_HEAD", "SA_CONFIG", "NSAMPLE"), [48],
         "MODEL.POINT_HEAD.SA_CONFIG.NSAMPLE: expected 2 scales to match RADIUS, got 1"),
        (
            ("MODEL", "POINT_HEAD", "SAMPLE_RANGE"), [0, 600],
            "MODEL.POINT_HEAD.SAMPLE_RANGE: expected 0 <= start"),
        (("MODEL", "POINT_HEAD", "TARGET_CONFIG", "BOX_CODER"), "PointBinResidualCoder",
         "MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER: expected 'PointBinResidual6DCoder'"),
        (("MODEL", "POINT_HEAD", "TARGET_CONFIG", "BOX_CODER_CONFIG", "mean_sizes"), [1],
         "BOX_CODER_CONFIG.mean_sizes: unknown key"),
        (("MODEL", "POINT_HEAD", "TARGET_CONFIG", "BOX_CODER_CONFIG", "use_mean_size"), True,
         "BOX_CODER_CONFIG.mean_size: use_mean_size needs 1"),
        (
            ("MODEL", "POST_PROCESSING", "NMS_CONFIG", "NMS_TYPE"), "nms_cpu",
            "NMS_CONFIG.NMS_TYPE: expected one of"),
        (("MODEL", "NAME"), "PointRCNN", "MODEL.NAME: expected one of"),
        (
            ("DATA_CONFIG", "POINT_CLOUD_RANGE"), [0, -40, -3, 70.4, 40],
            "DATA_CONFIG.POINT_CLOUD_RANGE: expected 6"),
        (
            ("DATA_CONFIG", "_BASE_CONFIG_"), "cfgs/x.yaml",
            "DATA_CONFIG._BASE_CONFIG_: includes are not supported"),
        (("EXTRA",), 1, "EXTRA: unknown key"),
    ],
)
def test_errors_name_the_key(det6d_dict, path, value, message):
    with pytest.raises(C.ConfigError) as e:
        C.from_dict(_mutate(det6d_dict, path, value))
    assert message in str(e.value)


def test_yaml_file_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("CLASS_NAMES: ['Car']\nMODEL: {NAME: Det6D}\n")
    with pytest.raises(
        C.ConfigError, match=r"bad\.yaml: (DATA_CONFIG|MODEL\.BACKBONE_3D): required key"
    ):
        C.from_yaml(p)
    with pytest.raises(C.ConfigError, match="cannot read config"):
        C.from_yaml(tmp_path / "missing.yaml")
    p.write_text("a: [1,\n")
    with pytest.raises(C.ConfigError, match="not valid yaml"):
        C.from_yaml(p)


def test_vocabulary_table_covers_the_keys():
    v = C.VOCABULARY
    for key in ("MODEL.BACKBONE_3D.SA_CONFIG.NPOINT_LIST",
                "MODEL.BACKBONE_3D.SA_CONFIG.DILATED_RADIUS_GROUP",
                "MODEL.POINT_HEAD.VOTE_CONFIG.MAX_TRANSLATION_RANGE",
                "MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER_CONFIG.angle_bin_num",
                "MODEL.POST_PROCESSING.NMS_CONFIG.NMS_THRESH", "DATA_CONFIG.POINT_CLOUD_RANGE"):
        assert key in v


def test_config_imports_neither_torch_nor_yaml_until_needed():
    code = ("import sys; import det6d_rt.config as C; "
            "c = C.from_dict(C.default_config().to_dict()); "
            "assert 'torch' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"
    code = "import sys; import det6d_rt.config as C; assert 'yaml' not in sys.modules; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"
