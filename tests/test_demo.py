"""``det6d-rt demo``: the shipped-model demo on the built-in sloped scene (det6d_rt.demo), its scene
file (det6d_rt.sim.demo) and the random-weight fallback's cache key.

The model here is a random-weight artifact placed in a temporary zoo folder under the shipped
model's name (``DET6D_ZOO_PATH`` is searched before the package's zoo): the tests check what the
demo prints and draws, not how good a model is."""

from __future__ import annotations

import re

import numpy as np
import pytest
from det6d_rt import demo, zoo
from det6d_rt.sim.demo import DEMO, FILE, load_demo_scene
from helpers import random_artifact


@pytest.fixture(scope="module")
def demo_zoo(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_zoo")
    random_artifact(root / "models", seed=5, name=demo.SHIPPED_MODEL)
    return root / "models"


@pytest.fixture
def in_demo_zoo(demo_zoo, monkeypatch, tmp_path):
    monkeypatch.setenv(zoo.ENV_VAR, str(demo_zoo))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return demo_zoo


def test_shipped_scene_holds_cars_on_slopes():
    s = load_demo_scene()
    assert FILE.stat().st_size < 1_000_000  # ships in the wheel
    assert s.points.dtype == np.float32 and s.points.shape[1] == 4 and len(s.points) > 10_000
    assert np.isfinite(s.points).all()
    cars = s.gt_names == "Car"
    assert cars.sum() == 5 and s.gt_boxes.shape == (len(s.gt_names), 9)
    pitch, roll = np.degrees(s.gt_boxes[cars, 7]), np.degrees(s.gt_boxes[cars, 8])
    assert pitch.min() < -2 and pitch.max() > 2  # downhill and uphill
    assert np.abs(roll).max() > 5  # a cross slope
    # only camera-FOV points were kept: all project into the image, in front of the camera
    rect = s.calib.lidar_to_rect(s.points[:, :3].astype(np.float64))
    assert (rect[:, 2] > 0).all()
    uvw = np.c_[rect, np.ones(len(rect))] @ s.calib.P2.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    h, w = s.image_shape
    assert (u >= 0).all() and (u < w).all() and (v >= 0).all() and (v < h).all()


def test_shipped_scene_is_what_the_simulator_writes(tmp_path):
    """The command in the module docstring remakes the shipped file: the same labels, and every
    point within 1 cm of a regenerated one (the ray caster's last bits may differ by CPU)."""
    pytest.importorskip("open3d")
    from det6d_rt import ops
    from det6d_rt.sim.demo import main

    assert main([str(tmp_path / "scene.npz")]) == 0
    new, old = load_demo_scene(tmp_path / "scene.npz"), load_demo_scene()
    assert list(new.gt_names) == list(old.gt_names)
    np.testing.assert_allclose(new.gt_boxes, old.gt_boxes, atol=1e-5)
    assert abs(len(new.points) - len(old.points)) <= 0.001 * len(old.points)
    _, cnt = ops.ball_query(np.ascontiguousarray(new.points[:, :3]),
                            np.ascontiguousarray(old.points[:, :3]), 0.01, 1)
    assert (cnt > 0).mean() > 0.999
    assert DEMO == {"seed": 7301, "frame": 6, "terrain": "slopes"}


def _parse_rows(out: str):
    rows = []
    for line in out.splitlines():
        m = re.match(r"\s*(\d+) (\w+)\s+([\d.]+)\s+(.*)", line)
        if m and "|" in line:
            rows.append((int(m.group(1)), m.group(2), float(m.group(3)),
                         [float(v) for v in m.group(4).split("|")[0].split()]))
    return rows


def test_demo_prints_degrees_truth_latency_and_draws(in_demo_zoo, capsys, tmp_path):
    pytest.importorskip("matplotlib")
    from det6d_rt import Detector

    pic = tmp_path / "demo.png"
    assert demo.run_demo(picture=pic, repeats=2, top=5) == 0
    out = capsys.readouterr().out
    assert f"model    {demo.SHIPPED_MODEL} (zoo: {in_demo_zoo / demo.SHIPPED_MODEL})" in out
    assert "RANDOM weights" in out  # the test artifact says what it is
    assert "camera field of view" in out
    lat = re.search(r"latency  ([\d.]+) ms median of 2 runs on \d+ threads, fp32: (.*)", out)
    assert lat and float(lat.group(1)) > 0
    stages = dict(re.findall(r"(\S+) ([\d.]+) ms", lat.group(2)))
    assert {"preprocess", "nms", "decode"} <= set(stages) and "total" not in stages
    assert re.search(r"yaw\s+pitch\s+roll\s+\| truth\s+yaw\s+pitch\s+roll\s+IoU3D", out)
    assert re.search(r"ground truth: 6 labelled objects \(5 Car\); \d+ matched", out)
    assert f"picture  {pic}" in out and pic.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the printed numbers are the detector's boxes, angles in degrees within (-180, 180]
    s = load_demo_scene()
    res = Detector(demo.SHIPPED_MODEL).run(s.points, calib=s.calib, image_shape=s.image_shape)
    rows = _parse_rows(out)
    assert len(rows) == min(5, len(res)) and len(res) > 0
    for k, name, score, vals in rows:
        b = res.boxes[k]
        assert name == res.names[k] and abs(score - res.scores[k]) <= 0.005
        np.testing.assert_allclose(vals[:6], b[:6], atol=0.051)
        deg = (np.degrees(b[6:9]) + 180.0) % 360.0 - 180.0
        deg = np.where(deg == -180.0, 180.0, deg)
        assert all(-180 < v <= 180 for v in vals[6:9])
        np.testing.assert_allclose(vals[6:9], deg, atol=0.051)


def test_demo_on_a_user_scan(in_demo_zoo, capsys, tmp_path):
    s = load_demo_scene()
    scan = tmp_path / "mine.bin"
    s.points.tofile(scan)
    assert demo.run_demo(scan, no_picture=True, repeats=1) == 0
    out = capsys.readouterr().out
    assert "scene    mine.bin: " in out and "| truth" not in out and "ground truth" not in out
    assert "picture" not in out


def test_demo_bad_input_is_one_line(in_demo_zoo, capsys, tmp_path):
    assert demo.run_demo(tmp_path / "nope.bin", no_picture=True) == 1
    assert "nope.bin: scan not found" in capsys.readouterr().err
    scan = tmp_path / "x.bin"
    np.zeros((10, 4), np.float32).tofile(scan)
    label = tmp_path / "x.txt"
    label.write_text("Car 0 0 0 0 0 10 10 1.5 1.6 4 0 1 10 0\n")
    assert demo.run_demo(scan, label=label, no_picture=True) == 1
    assert "expected --calib with it" in capsys.readouterr().err
    odd = tmp_path / "odd.bin"
    np.zeros(5, np.float32).tofile(odd)  # not a multiple of 4 floats
    assert demo.run_demo(odd, no_picture=True) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err


def test_match_ground_truth_greedy_by_score_and_class():
    gt = np.array([[10, 0, 0, 4, 2, 1.5, 0, 0, 0], [20, 0, 0, 4, 2, 1.5, 0, 0, 0]], np.float32)
    det = np.array([[10.2, 0, 0, 4, 2, 1.5, 0, 0, 0],   # overlaps gt 0
                    [10.0, 0, 0, 4, 2, 1.5, 0, 0, 0],   # overlaps gt 0 best, lower score
                    [20.0, 0, 0, 4, 2, 1.5, 0, 0, 0],   # gt 1, but another class
                    [40.0, 0, 0, 4, 2, 1.5, 0, 0, 0]], np.float32)  # nothing
    scores = np.array([0.9, 0.5, 0.8, 0.7])
    m = demo.match_ground_truth(det, scores, gt, names=["Car", "Car", "Van", "Car"],
                                gt_names=["Car", "Car"])
    assert m.tolist() == [0, -1, -1, -1]  # the higher score takes gt 0; no class mixing
    assert demo.match_ground_truth(det, scores, gt).tolist() == [0, -1, 1, -1]
    assert demo.match_ground_truth(det[:0], scores[:0], gt).tolist() == []


def test_random_fallback_cache_key_follows_the_sources(tmp_path):
    pytest.importorskip("det6d_export")
    src = demo._random_sources()
    names = {p.name for p in src}
    assert {"exporter.py", "plan.py", "artifact.py", "config.py", "det6d_car.yaml"} <= names
    copies = []
    for i, f in enumerate(src):
        c = tmp_path / str(i) / f.name
        c.parent.mkdir()
        c.write_bytes(f.read_bytes())
        copies.append(c)
    assert demo.random_key(copies) == demo.random_key() and len(demo.random_key()) == 12
    exporter = next(c for c in copies if c.name == "exporter.py")
    exporter.write_bytes(exporter.read_bytes() + b"\n# a later commit\n")
    assert demo.random_key(copies) != demo.random_key()


def test_cli_demo_arguments(capsys):
    from det6d_rt.cli import main

    with pytest.raises(SystemExit):
        main(["demo", "--repeats", "0"])
    assert "--repeats: expected >= 1, got 0" in capsys.readouterr().err
