"""det6d_rt.zoo: list / path / Detector("<name>") over a temporary zoo folder (DET6D_ZOO_PATH)
holding an artifact exported from a random-weight checkpoint — the mechanism, not a shipped model;
and the smoke test of benchmarks/eval_zoo.py on a 2-frame simulated set."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from det6d_rt import zoo
from det6d_rt.runtime import ArtifactError
from helpers import random_artifact

REPO = Path(__file__).resolve().parents[1]
NAME = "random_weights_test"


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    random_artifact(root / "models", seed=4, name=NAME)
    (root / "models" / "random.pth").unlink()
    (root / "models" / "no_manifest").mkdir()
    (root / "models" / "no_manifest" / "README.md").write_text("not an artifact\n")
    bad = root / "models" / "broken"
    bad.mkdir()
    (bad / "manifest.json").write_text("{not json")
    return root / "models"


@pytest.fixture
def in_zoo(zoo_dir, monkeypatch):
    monkeypatch.setenv(zoo.ENV_VAR, str(zoo_dir))
    return zoo_dir


def test_package_zoo_lists_only_valid_artifacts(monkeypatch):
    monkeypatch.delenv(zoo.ENV_VAR, raising=False)
    assert zoo.search_dirs() == [zoo.PACKAGE_DIR]
    names = zoo.list()
    assert names == sorted(names)
    for n in names:  # whatever ships: a folder of the package with a loadable manifest
        p = zoo.path(n)
        assert p.parent == zoo.PACKAGE_DIR and (p / "manifest.json").is_file()
    assert NAME not in names


def test_list_and_path_with_an_extra_folder(in_zoo):
    names = zoo.list()
    assert NAME in names
    assert "no_manifest" not in names and "broken" not in names  # not valid artifacts
    assert zoo.path(NAME) == in_zoo / NAME
    with pytest.raises(KeyError, match=rf"no zoo model 'nope'; known models: .*{NAME}") as e:
        zoo.path("nope")
    assert "DET6D_ZOO_PATH" in str(e.value)
    with pytest.raises(TypeError, match="name: expected a zoo model name"):
        zoo.path(3)


def test_first_search_folder_wins(zoo_dir, tmp_path, monkeypatch):
    other = tmp_path / "other"
    shutil.copytree(zoo_dir / NAME, other / NAME)
    monkeypatch.setenv(zoo.ENV_VAR, f"{other}{os.pathsep}{zoo_dir}")
    assert zoo.path(NAME) == other / NAME
    assert zoo.list().count(NAME) == 1


def test_detector_resolves_a_zoo_name(in_zoo, rng):
    from det6d_rt import Detector

    pts = np.c_[rng.uniform(0, 60, (4000, 1)), rng.uniform(-30, 30, (4000, 1)),
                rng.uniform(-2, 1, (4000, 1)), rng.uniform(0, 1, (4000, 1))].astype(np.float32)
    by_name = Detector(NAME, num_threads=1)
    by_path = Detector(str(in_zoo / NAME), num_threads=1)
    assert by_name.path == in_zoo / NAME
    a, b = by_name.run(pts), by_path.run(pts)
    assert len(a) == len(b) and np.array_equal(a.boxes, b.boxes)


def test_detector_unknown_name_lists_the_zoo(in_zoo, tmp_path, monkeypatch):
    from det6d_rt import Detector

    with pytest.raises(ArtifactError, match=rf"nope: artifact not found: neither a folder nor a "
                                            rf"zoo model name \(zoo models: .*{NAME}"):
        Detector("nope")
    # An existing folder of the same name in the working directory is a path, not a zoo name.
    monkeypatch.chdir(tmp_path)
    (tmp_path / NAME).mkdir()
    with pytest.raises(ArtifactError, match=r"manifest\.json: artifact manifest not found"):
        Detector(NAME)
    # A path that does not exist keeps the runtime's own message.
    with pytest.raises(ArtifactError, match=r"no/such/dir: artifact not found \(expected"):
        Detector("no/such/dir")


# --- benchmarks/eval_zoo.py -------------------------------------------------------------------


def _eval_zoo():
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import eval_zoo
    finally:
        sys.path.pop(0)
    return eval_zoo


def _car(x, y, yaw=-np.pi / 2):
    # Camera-box anno of a 4 × 1.6 × 1.5 m car at LiDAR (x, y) (camera x = −y, z = x), heading
    # along LiDAR x (rotation_y = −π/2).
    return {"name": "Car", "location": [-y, 1.6, x], "dimensions": [4.0, 1.5, 1.6],
            "rotation_y": yaw}


def _anno(cars, scores=None):
    from det6d_rt.data.kitti import empty_anno

    a = empty_anno(len(cars))
    for i, c in enumerate(cars):
        a["name"][i] = c["name"]
        a["location"][i] = c["location"]
        a["dimensions"][i] = c["dimensions"]
        a["rotation_y"][i] = c["rotation_y"]
    if scores is not None:
        a["score"] = np.asarray(scores, dtype=np.float64)
    return a


def test_count_found_matches_each_car_once():
    ez = _eval_zoo()
    gt = _anno([_car(10, 0), _car(20, 5), _car(30, -5)])
    # Two detections on car 0 (only one may count), one 0.4 m off car 1 in x: BEV IoU
    # (3.6·1.6)/(2·4·1.6 − 3.6·1.6) = 0.818 ≥ 0.5; one 3 m off car 2: IoU (1·1.6)/(7·1.6) < 0.5.
    dt = _anno([_car(10, 0), _car(10.1, 0), _car(20.4, 5), _car(33, -5)], [0.9, 0.8, 0.7, 0.6])
    out = ez.count_found({"f": gt}, {"f": dt})
    assert out == {"cars": 3, "found": 2, "missed": 1, "outside_range": 0}
    ceil = ez.count_found({"f": gt}, {"f": ez.gt_as_detections(gt)})
    assert ceil["found"] == 3 and ceil["missed"] == 0


def test_eval_zoo_smoke(zoo_dir, tmp_path):
    pytest.importorskip("open3d")
    pytest.importorskip("matplotlib")
    from det6d_rt.data.calib import Calibration
    from det6d_rt.data.kitti import anno_to_lidar_boxes, read_label
    from det6d_rt.sim.cli import generate

    ez = _eval_zoo()
    data = tmp_path / "data"
    ids = generate(data / "sim_flat", 2, seed=11, terrain="flat", beams=32, progress=False)
    (data / "sim_flat" / "ImageSets").mkdir(exist_ok=True)
    (data / "sim_flat" / "ImageSets" / "test.txt").write_text("\n".join(ids) + "\n")
    out = tmp_path / "res" / "table.md"
    rc = ez.main([str(zoo_dir / NAME), "--data", str(data), "--sets", "sim_flat",
                  "--angles=0,20", "--cache", str(tmp_path / "cache"), "--threads", "1",
                  "--out", str(out), "--json", str(tmp_path / "res.json")])
    assert rc == 0
    table = out.read_text()
    assert "| sim_flat | 2 | model |" in table and "| sim_flat | 2 | ceiling |" in table
    res = json.loads((tmp_path / "res.json").read_text())
    ceil = res["sets"]["sim_flat"]["ceiling"]
    # The ground truth scored as detections: every car a true positive with no error.
    n_cars = sum(int((read_label(data / "sim_flat" / "label_2" / f"{i}.txt")["name"] == "Car")
                     .sum()) for i in ids)
    assert ceil["num_tp"] == n_cars > 0
    assert ceil["ATS"] == ceil["ASS"] == ceil["AOS"] == 100.0
    assert ceil["yaw_err"] == ceil["pitch_err"] == ceil["roll_err"] == 0.0
    assert 0 < ceil["3d_mod"] <= 100  # 2 frames: the KITTI threshold sampling caps it
    assert [r["angle_deg"] for r in res["slope"]] == [0.0, 20.0]
    # The 20° variant was warped at that fixed angle: far cars carry pitch −20°.
    f = ids[0]
    calib = Calibration.from_file(tmp_path / "cache" / "angle_20" / "calib" / f"{f}.txt")
    lab = read_label(tmp_path / "cache" / "angle_20" / "label_2" / f"{f}.txt")
    boxes = anno_to_lidar_boxes(lab, calib)
    far = boxes[:, 0] > 35  # beyond the farthest hinge (30 m) and its 4 m transition
    assert far.any()
    assert np.allclose(boxes[far, 7], -np.deg2rad(20), atol=1e-4)
    png = Path(res["curve"])
    assert png == out.parent / "ap_vs_slope.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Without a model: the same ceiling.
    assert ez.main(["--ceiling-only", "--data", str(data), "--sets", "sim_flat", "--no-curve",
                    "--json", str(tmp_path / "c.json")]) == 0
    only = json.loads((tmp_path / "c.json").read_text())["sets"]["sim_flat"]
    assert only["model"] is None and only["ceiling"] == ceil


def test_eval_zoo_ceiling_only_needs_no_model(tmp_path):
    ez = _eval_zoo()
    with pytest.raises(SystemExit):
        ez.main(["--data", str(tmp_path)])  # neither a model nor --ceiling-only
    with pytest.raises(SystemExit):
        ez.main(["--ceiling-only", "--data", str(tmp_path), "--sets", "sim_flat", "--no-curve"])


def test_eval_zoo_card_section_is_replaced_in_place(tmp_path):
    ez = _eval_zoo()
    card = tmp_path / "README.md"
    card.write_text("# model\n\nintro\n\n## Metrics\n\nold text\n\n## Limits\n\nsim only\n")
    ez.write_card_section(card, "| t | 1 |\n")  # no markers yet: appended
    assert card.read_text().endswith(f"{ez.CARD_BEGIN}\n| t | 1 |\n{ez.CARD_END}\n")
    text = card.read_text().replace(f"{ez.CARD_BEGIN}\n| t | 1 |\n{ez.CARD_END}\n", "")
    # markers inside the card: only what lies between them changes
    card.write_text(f"# model\n\n## Metrics\n\n{ez.CARD_BEGIN}\nold\n{ez.CARD_END}\n\n## Limits\n")
    ez.write_card_section(card, "| t | 2 |\n")
    assert card.read_text() == (f"# model\n\n## Metrics\n\n{ez.CARD_BEGIN}\n| t | 2 |\n"
                                f"{ez.CARD_END}\n\n## Limits\n")
    assert "old text" in text  # the first card kept its own prose
