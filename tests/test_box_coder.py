"""Det6D box code: C++ decoder vs a plain per-row reference, the numpy mirror and case_a; encoder
round trips, bin boundaries, the pitch gate at exactly 0.5, variants, config parsing, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import assert_close

from det6d_rt import ops
from det6d_rt.box_coder import BoxCode, decode_boxes_numpy, encode_boxes

DEG = math.pi / 180


def ref_decode_row(code, point, nb=12, pitch="ground_aware", roll="none", thr=10.0, factor=45.0):
    """DESIGN.md §5 read literally, one row, float64."""
    box = [point[k] + code[k] for k in range(3)] + [math.exp(code[k]) for k in range(3, 6)]
    logits = list(code[6:6 + nb])
    b = logits.index(max(logits))
    box.append((b + code[6 + nb + b]) * 2 * math.pi / nb)
    c = 6 + 2 * nb
    if pitch == "none":
        box.append(0.0)
    elif pitch == "direct":
        box.append(code[c])
        c += 1
    else:
        on = 1 / (1 + math.exp(-code[c])) >= 0.5
        r = code[c + 1]
        val = (-thr * DEG - factor * DEG * r) if pitch == "ground_aware" else factor * DEG * r
        box.append(val if on else 0.0)
        c += 2
    box.append(code[c] if roll == "direct" else 0.0)
    return box


def random_codes(rng, n, cfg):
    c = rng.normal(0, 1, (n, cfg.code_size)).astype(np.float32)
    c[:, 3:6] = rng.normal([1.36, 0.47, 0.44], 0.25, (n, 3))
    c[:, 6 + cfg.angle_bin_num:6 + 2 * cfg.angle_bin_num] = rng.uniform(-0.5, 0.5, (n, cfg.angle_bin_num))
    return c, rng.uniform(-40, 40, (n, 3)).astype(np.float32)


CONFIGS = [
    BoxCode(),
    BoxCode(pitch="ground_aware_minus"),
    BoxCode(pitch="direct"),
    BoxCode(pitch="ground_aware", roll="direct"),
    BoxCode(angle_bin_num=8, pitch="direct", roll="direct", threshold_deg=5, factor_deg=30),
    BoxCode(pitch="none"),
]


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.pitch}-{c.roll}-{c.angle_bin_num}")
def test_decode_matches_reference(rng, cfg):
    codes, pts = random_codes(rng, 300, cfg)
    got = ops.decode_boxes(codes, pts, cfg)
    assert got.shape == (300, 9) and got.dtype == np.float32
    ref = np.array([ref_decode_row(c.astype(np.float64), p.astype(np.float64), cfg.angle_bin_num, cfg.pitch,
                                   cfg.roll, cfg.threshold_deg, cfg.factor_deg) for c, p in zip(codes, pts)])
    assert_close(got, ref, rtol=1e-6, atol=1e-5, name="decode vs reference")
    assert_close(got, decode_boxes_numpy(codes, pts, cfg), rtol=3e-7, atol=1e-7, name="decode vs numpy mirror")
    if cfg.pitch not in ("direct", "none"):
        gate_on = codes[:, cfg.pitch_start] >= 0
        assert np.array_equal(got[:, 7] != 0, gate_on)


def test_case_a_decode(case_a_dir):
    z = np.load(case_a_dir / "intermediates.npz")
    cfg = BoxCode.from_openpcdet(
        {"use_mean_size": False, "angle_bin_num": 12, "ground_aware": True, "threshold": 10, "factor": 45,
         "minus": False})
    assert cfg == BoxCode() and cfg.code_size == 32
    got = ops.decode_boxes(z["head_reg_codes"], z["vote_xyz"][0], cfg)
    assert_close(got, z["head_box_preds"], rtol=0, atol=1e-5, name="case_a head_box_preds")
    assert_close(decode_boxes_numpy(z["head_reg_codes"], z["vote_xyz"][0]), z["head_box_preds"], rtol=0,
                 atol=1e-5, name="numpy mirror")


def test_gate_at_exactly_one_half():
    codes = np.zeros((6, 32), np.float32)
    codes[:, 30] = [0.0, -0.0, 1e-30, -1e-3, -1e-6, 5.0]
    codes[:, 31] = 0.2
    ry = ops.decode_boxes(codes, np.zeros((6, 3), np.float32))[:, 7]
    pitched = np.float32(-10 * DEG) - np.float32(0.2) * np.float32(45 * DEG)
    assert ry.tolist() == [pitched, pitched, pitched, 0.0, 0.0, pitched]
    assert decode_boxes_numpy(codes, np.zeros((6, 3)))[:, 7].tolist() == ry.tolist()


def test_gate_matches_torch_float32_sigmoid():
    torch = pytest.importorskip("torch")
    g = -np.logspace(-9, -5, 400).astype(np.float32)
    g = np.r_[g, -g, 0.0].astype(np.float32)
    codes = np.zeros((len(g), 32), np.float32)
    codes[:, 30] = g
    codes[:, 31] = 0.3
    want = (torch.sigmoid(torch.from_numpy(g)) >= 0.5).numpy()
    assert np.array_equal(ops.decode_boxes(codes, np.zeros((len(g), 3)))[:, 7] != 0, want)
    assert np.array_equal(decode_boxes_numpy(codes, np.zeros((len(g), 3)))[:, 7] != 0, want)


def test_argmax_ties_take_first_and_rz_not_wrapped():
    codes = np.zeros((2, 32), np.float32)
    codes[0, 6 + 3] = codes[0, 6 + 7] = 2.0
    codes[0, 18 + 3], codes[0, 18 + 7] = 0.1, -0.2
    codes[1, 6 + 11] = 1.0
    codes[1, 18 + 11] = 0.4
    rz = ops.decode_boxes(codes, np.zeros((2, 3)))[:, 6]
    assert rz[0] == pytest.approx(3.1 * 30 * DEG, rel=1e-6)
    assert rz[1] == pytest.approx(11.4 * 30 * DEG, rel=1e-6) and rz[1] > math.pi


def ring(x):
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.pitch}-{c.roll}-{c.angle_bin_num}")
def test_encode_decode_round_trip(rng, cfg):
    n = 500
    thr = cfg.threshold_rad
    boxes = np.c_[rng.uniform(-40, 40, (n, 3)), rng.uniform(0.3, 5, (n, 3)), rng.uniform(-7, 7, n),
                  rng.uniform(-0.6, 0.6, n), rng.uniform(-0.4, 0.4, n)]
    if cfg.pitch == "ground_aware":
        boxes[::2, 7] = -rng.uniform(thr + 1e-3, 0.8, len(boxes[::2]))
        boxes[1::2, 7] = 0.0
    elif cfg.pitch == "ground_aware_minus":
        boxes[::2, 7] = rng.choice([-1, 1], len(boxes[::2])) * rng.uniform(thr + 1e-3, 0.8, len(boxes[::2]))
        boxes[1::2, 7] = 0.0
    elif cfg.pitch == "none":
        boxes[:, 7] = 0.0
    if cfg.roll == "none":
        boxes[:, 8] = 0.0
    pts = boxes[:, :3] + rng.normal(0, 1, (n, 3))
    code = encode_boxes(boxes, pts, cfg, as_logits=True)
    assert code.shape == (n, cfg.code_size) and code.dtype == np.float32
    for dec in (ops.decode_boxes(code, pts.astype(np.float32), cfg), decode_boxes_numpy(code, pts, cfg)):
        assert_close(dec[:, :6], boxes[:, :6], rtol=2e-6, atol=1e-5, name="centre/dims")
        assert np.abs(ring(dec[:, 6] - boxes[:, 6])).max() < 1e-5
        assert_close(dec[:, 7:], boxes[:, 7:], rtol=0, atol=1e-5, name="pitch/roll")
        delta = 2 * np.pi / cfg.angle_bin_num
        assert dec[:, 6].min() >= -delta / 2 - 1e-6 and dec[:, 6].max() < 2 * np.pi - delta / 2 + 1e-6


def test_encoder_targets_and_bin_boundaries():
    cfg = BoxCode()
    d = 30 * DEG
    rz = np.array([-15 * DEG, 15 * DEG, 15 * DEG - 1e-9, 2 * np.pi - 15 * DEG, 2 * np.pi - 15 * DEG - 1e-15,
                   -1e-17, 345 * DEG, 7 * d])
    n = len(rz)
    boxes = np.c_[np.zeros((n, 3)), np.ones((n, 3)), rz, np.zeros((n, 2))]
    code = encode_boxes(boxes, np.zeros((n, 3)), cfg).astype(np.float64)
    bins = code[:, 6:18].argmax(1)
    assert np.all(code[:, 6:18].sum(1) == 1)  # one-hot
    assert bins.tolist() == [0, 1, 0, 0, 11, 0, 0, 7]
    res = code[np.arange(n), 18 + bins]
    assert res[0] == pytest.approx(-0.5) and res[1] == pytest.approx(-0.5) and res[2] == pytest.approx(0.5, abs=1e-6)
    assert np.all((res >= -0.5) & (res <= 0.5))
    assert np.count_nonzero(code[:, 18:30]) == np.count_nonzero(res)  # residual only in the target bin
    # Pitch label and residual (official ground-aware rule).
    b = np.c_[np.zeros((4, 3)), np.ones((4, 3)), np.zeros(4), [-0.5, -10 * DEG, 0.05, -11 * DEG], np.zeros(4)]
    c = encode_boxes(b, np.zeros((4, 3)), cfg)
    assert c[:, 30].tolist() == [1.0, 0.0, 0.0, 1.0]
    assert c[0, 31] == pytest.approx((-10 * DEG + 0.5) / (45 * DEG)) and c[1, 31] == 0 and c[2, 31] == 0
    # Dims below MIN_DIM are clamped before the log.
    z = encode_boxes(np.c_[np.zeros((1, 3)), [[0.0, 1.0, -1.0]], np.zeros((1, 1))], np.zeros((1, 3)))
    assert np.isfinite(z).all() and z[0, 3] == np.float32(np.log(1e-5))


def test_decoded_rotation_matches_scipy(rng):
    from scipy.spatial.transform import Rotation

    cfg = BoxCode(pitch="direct", roll="direct")
    codes, pts = random_codes(rng, 50, cfg)
    boxes = ops.decode_boxes(codes, pts, cfg).astype(np.float64)
    want = Rotation.from_euler("zyx", boxes[:, 6:9]).as_matrix()
    assert_close(ops.rotation_matrices(boxes), want, rtol=0, atol=1e-12)
    corners = ops.boxes_to_corners(boxes)
    local = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1],
                      [-1, 1, 1]]) / 2
    want_c = np.einsum("nij,nkj->nki", want, local[None] * boxes[:, None, 3:6]) + boxes[:, None, :3]
    assert_close(corners, want_c, rtol=0, atol=1e-9)


def test_yaml_section_resolves_to_the_same_code():
    from det6d_rt import config as C

    for name in C.CONFIG_NAMES:
        section = C.default_config(name).coder
        code = section.to_code()
        raw = {k: v for k, v in C._dump(section).items()}
        assert code == BoxCode.from_openpcdet({**raw, "name": section.name})
        assert section.code_size == code.code_size and section.layout() == code.layout()
    det6d = C.default_config("det6d_car").coder
    assert det6d.to_code() == BoxCode() and det6d.pitch == "ground_aware"
    codes = np.random.default_rng(0).normal(0, 1, (16, 32)).astype(np.float32)
    pts = np.zeros((16, 3), np.float32)
    assert_close(ops.decode_boxes(codes, pts, det6d), ops.decode_boxes(codes, pts), rtol=0, atol=0)
    with pytest.raises(ValueError, match="use_mean_size: expected False"):
        C.BoxCoderConfig(use_mean_size=True, mean_size=((3.9, 1.6, 1.56),)).to_code()
    assert BoxCode(roll="direct").layout()["roll"] == (32, 33)
    assert BoxCode(pitch="direct").layout()["pitch"] == (30, 31)


def test_config_parsing_and_bad_input():
    minus = BoxCode.from_openpcdet({"use_mean_size": False, "minus": True})
    assert minus.pitch == "ground_aware_minus"
    direct = BoxCode.from_openpcdet({"use_mean_size": False, "ground_aware": False})
    assert direct.pitch == "direct" and direct.code_size == 31
    assert BoxCode(roll="direct").code_size == 33
    sasa = BoxCode.from_openpcdet(
        {"name": "PointBinResidualCoder", "use_mean_size": False, "angle_bin_num": 12})
    assert sasa.pitch == "none" and sasa.code_size == 30
    with pytest.raises(ValueError, match="name"):
        BoxCode.from_openpcdet({"name": "ResidualCoder", "use_mean_size": False})
    with pytest.raises(ValueError, match="pred_velo"):
        BoxCode.from_openpcdet({"use_mean_size": False, "pred_velo": True})
    with pytest.raises(ValueError, match="use_mean_size"):
        BoxCode.from_openpcdet({"use_mean_size": True})
    with pytest.raises(ValueError, match="unknown keys"):
        BoxCode.from_openpcdet({"use_mean_size": False, "bins": 3})
    with pytest.raises(ValueError, match="pitch"):
        BoxCode(pitch="up")
    with pytest.raises(ValueError, match=r"codes: expected shape \(n, 32\), got \(4, 31\)"):
        ops.decode_boxes(np.zeros((4, 31)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"points: expected shape \(4, 3\)"):
        ops.decode_boxes(np.zeros((4, 32)), np.zeros((3, 3)))
    bad = np.zeros((4, 32))
    bad[2, 5] = np.nan
    with pytest.raises(ValueError, match=r"codes: expected finite values.*row \(2,\)"):
        ops.decode_boxes(bad, np.zeros((4, 3)))
    with pytest.raises(TypeError, match="config"):
        ops.decode_boxes(np.zeros((4, 32)), np.zeros((4, 3)), {"angle_bin_num": 12})
    assert ops.decode_boxes(np.zeros((0, 32)), np.zeros((0, 3))).shape == (0, 9)


def test_encoder_rejects_non_finite():
    b = np.zeros((3, 9))
    b[:, 3:6] = 1.0
    b[2, 7] = np.inf
    with pytest.raises(ValueError, match=r"boxes: expected finite values.*row \(2,\)"):
        encode_boxes(b, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"points: expected shape \(2, 3\), got \(3, 3\)"):
        encode_boxes(b[:2], np.zeros((3, 3)))


def test_huge_log_sizes_decode_to_inf_and_any_float_is_safe():
    # Sizes are exp(code) as in the official decoder (no clamp): Inf beyond ~88.7, which the
    # Detector drops before NMS. The private decoder takes any floats without reading out of range.
    from det6d_rt import _ext
    from det6d_rt.ops.geometry import _coder_args

    code = BoxCode()
    codes = np.zeros((4, code.code_size), np.float32)
    codes[:, 3:6] = [[88.0] * 3, [89.0] * 3, [100.0] * 3, [1e30] * 3]
    out = ops.decode_boxes(codes, np.zeros((4, 3), np.float32))
    assert np.isfinite(out[0]).all() and np.isinf(out[1:, 3:6]).all()
    bad = np.full((3, code.code_size), np.nan, np.float32)
    bad[1] = np.inf
    bad[2, 6:18] = -np.inf  # every bin logit -Inf: the first bin wins the tie
    bad[2, 18:30] = 0.25
    got = _ext.decode_boxes(bad, np.zeros((3, 3), np.float32), *_coder_args(code))
    assert got.shape == (3, 9) and got[2, 6] == np.float32(0.25) * np.float32(2 * np.pi / 12)
    with pytest.raises(ValueError, match=r"codes: expected finite values, got nan at row \(0,\)"):
        ops.decode_boxes(bad, np.zeros((3, 3), np.float32))


def test_box_code_is_a_leaf():
    """det6d_rt.box_code imports neither the config nor the ops (every coder reads it)."""
    import subprocess
    import sys

    from helpers import child_env

    code = ("import sys, det6d_rt.box_code; "
            "print(sorted(m for m in sys.modules if m.startswith('det6d_rt.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=child_env(), check=True).stdout
    # the package itself loads the compiled _ext (its __version__); nothing else comes in
    assert eval(out) == ["det6d_rt._ext", "det6d_rt.box_code"]


def test_from_keys_is_the_one_pitch_rule():
    from det6d_rt import config as C

    assert BoxCode.from_keys().pitch == "ground_aware"
    assert BoxCode.from_keys(minus=True).pitch == "ground_aware_minus"
    assert BoxCode.from_keys(ground_aware=False, roll="direct").code_size == 32
    assert BoxCode.from_keys("PointBinResidualCoder", minus=True) == BoxCode(pitch="none")
    with pytest.raises(ValueError, match="name: expected one of"):
        BoxCode.from_keys("ResidualCoder")
    with pytest.raises(ValueError, match="roll: a roll column needs"):
        BoxCode.from_openpcdet({"name": "PointBinResidualCoder", "use_mean_size": False,
                                "roll": "direct"})
    # the yaml section reads the same rule, mean sizes or not (they scale values, not columns)
    section = C.BoxCoderConfig(ground_aware=False, roll="direct", use_mean_size=True,
                               mean_size=((3.9, 1.6, 1.56),))
    assert section.code == BoxCode(pitch="direct", roll="direct")
    assert section.pitch == "direct" and section.code_size == 32
    # the C++ decoder's mode numbers (det6d::BoxCode): one table, one place
    assert BoxCode(pitch="none", roll="direct").cpp_args()[1:3] == (3, 1)
    assert BoxCode().cpp_args() == (12, 0, 0, np.deg2rad(10.0), np.deg2rad(45.0))
