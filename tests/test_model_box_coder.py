"""The torch box coder against the numpy / C++ coders of det6d_rt.box_coder; its round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from det6d_rt import config as C  # noqa: E402
from det6d_rt.model.box_coder import decode_boxes, encode_boxes  # noqa: E402


def _codes(rng, n, size):
    c = rng.normal(0, 1, (n, size)).astype(np.float32)
    c[:, 30:31] = np.where(np.abs(c[:, 30:31]) < 1e-3, 0.5, c[:, 30:31]) if size > 30 else c[
        :, 30:31]
    return c


@pytest.mark.parametrize("extra", [{}, {"minus": True}, {"ground_aware": False},
                                   {"roll": "direct"}, {"ground_aware": False, "roll": "direct"}])
def test_decode_matches_numpy_coder(rng, extra):
    from det6d_rt.box_coder import BoxCode, decode_boxes_numpy

    d = {"use_mean_size": False, "angle_bin_num": 12, "ground_aware": True, "threshold": 10,
         "factor": 45, "minus": False, **extra}
    ours = C.BoxCoderConfig(**{k: v for k, v in d.items()})
    theirs = BoxCode.from_openpcdet(d)
    codes = _codes(rng, 500, ours.code_size)
    pts = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    got = decode_boxes(torch.from_numpy(codes), torch.from_numpy(pts), ours).numpy()
    want = decode_boxes_numpy(codes, pts, theirs)
    keep = [0, 1, 2, 6, 7, 8]
    np.testing.assert_array_equal(got[:, keep], want[:, keep])
    # dims: torch's exp (the official one; bit-exact on case_a) and numpy's differ by <= 1 ulp
    np.testing.assert_allclose(got[:, 3:6], want[:, 3:6], rtol=3e-7, atol=0)
    try:
        from det6d_rt import ops
    except ImportError:
        return
    np.testing.assert_allclose(got, ops.decode_boxes(codes, pts, theirs), rtol=0, atol=2e-6)


def test_3dssd_coder_and_mean_size(rng):
    coder = C.default_config("3dssd_sasa_car").coder
    assert coder.code_size == 30 and not coder.is_6d
    codes = _codes(rng, 50, 30)
    pts = rng.uniform(-20, 20, (50, 3)).astype(np.float32)
    out = decode_boxes(torch.from_numpy(codes), torch.from_numpy(pts), coder).numpy()
    b = codes[:, 6:18].argmax(1)
    rz = (b + codes[np.arange(50), 18 + b]) * np.float32(2 * math.pi / 12)
    np.testing.assert_allclose(out[:, 6], rz, rtol=1e-6)
    assert np.all(out[:, 7:] == 0)
    np.testing.assert_allclose(out[:, :3], codes[:, :3] + pts, rtol=1e-6)
    ms = C.BoxCoderConfig(
        name="PointBinResidualCoder", use_mean_size=True, mean_size=((3.9, 1.6, 1.56),))
    cls = torch.ones(50, dtype=torch.long)
    out2 = decode_boxes(torch.from_numpy(codes), torch.from_numpy(pts), ms, cls).numpy()
    diag = math.hypot(3.9, 1.6)
    np.testing.assert_allclose(out2[:, 0], codes[:, 0] * diag + pts[:, 0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out2[:, 3:6], np.exp(codes[:, 3:6]) * [3.9, 1.6, 1.56], rtol=1e-5)


def test_encode_decode_round_trip(rng):
    coder = C.default_config("det6d_car").coder
    n = 200
    boxes = np.c_[rng.uniform(0, 50, (n, 3)), rng.uniform(0.5, 5, (n, 3)),
                  rng.uniform(-math.pi, math.pi, n),
                  np.where(rng.random(n) < 0.5, rng.uniform(-0.6, -0.2, n), 0.0), np.zeros(n)]
    pts = boxes[:, :3] + rng.normal(0, 0.5, (n, 3))
    code = encode_boxes(torch.from_numpy(boxes), torch.from_numpy(pts), coder)
    assert code.shape == (n, 32)
    code[:, 30] = torch.where(code[:, 30] > 0.5, 10.0, -10.0)  # label → a confident logit
    dec = decode_boxes(code.float(), torch.from_numpy(pts).float(), coder).numpy()
    np.testing.assert_allclose(dec[:, :6], boxes[:, :6], atol=1e-4, rtol=1e-5)
    d_rz = np.angle(np.exp(1j * (dec[:, 6] - boxes[:, 6])))
    np.testing.assert_allclose(d_rz, 0, atol=1e-5)
    np.testing.assert_allclose(dec[:, 7], boxes[:, 7], atol=1e-5)


@pytest.mark.parametrize("extra", [{}, {"minus": True}, {"ground_aware": False}])
def test_encode_matches_numpy_coder(rng, extra):
    from det6d_rt.box_coder import encode_boxes as encode_numpy

    section = C.BoxCoderConfig(**extra)
    n = 100
    boxes = np.c_[rng.uniform(0, 50, (n, 3)), rng.uniform(0.5, 5, (n, 3)),
                  rng.uniform(-math.pi, math.pi, n), rng.uniform(-0.6, 0.6, n), np.zeros(n)]
    pts = boxes[:, :3] + rng.normal(0, 0.5, (n, 3))
    got = encode_boxes(torch.from_numpy(boxes), torch.from_numpy(pts), section).numpy()
    want = encode_numpy(boxes, pts, section.to_code())
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_roll_column_round_trip_and_errors():
    """``roll: direct`` (our extension): one more column after the pitch block, encoded and decoded
    as the regressed roll; only on the 6D coder."""
    d = C.default_config("det6d_car").to_dict()
    bc = d["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]
    bc.update(ground_aware=False, roll="direct")
    coder = C.from_dict(d).coder
    assert coder.code_size == 32 and coder.layout()["roll"] == (31, 32)
    boxes = torch.tensor([[10.0, 2, -1, 4, 1.8, 1.5, 0.7, -0.2, 0.1],
                          [30.0, -5, 1, 4.5, 1.9, 1.6, -2.5, 0.15, -0.08]])
    pts = boxes[:, :3] + 0.3
    codes = encode_boxes(boxes, pts, coder)
    assert codes[:, 30].tolist() == pytest.approx([-0.2, 0.15]) and \
        codes[:, 31].tolist() == pytest.approx([0.1, -0.08])
    back = decode_boxes(codes, pts, coder)
    torch.testing.assert_close(back[:, 7:9], boxes[:, 7:9])
    bc["roll"] = "banked"
    with pytest.raises(C.ConfigError, match=r"BOX_CODER_CONFIG\.roll: expected one of"):
        C.from_dict(d)
    s3 = C.default_config("3dssd_sasa_car").to_dict()
    s3["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]["roll"] = "direct"
    with pytest.raises(C.ConfigError, match=r"roll: a roll column needs the PointBinResidual6DCoder"):
        C.from_dict(s3)
