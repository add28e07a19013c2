"""The shipped zoo model ``det6d_car_sim``: its artifact loads with every checksum verified, and on the
built-in simulated sloped scene (det6d_rt.sim.demo) it finds the cars its model card says it finds.

The expectation lives in ``zoo/det6d_car_sim/expected.json`` (written with the model card when the model
is exported into the zoo): the indices of the demo scene's cars found at BEV IoU ≥ ``min_iou_bev``
with score ≥ ``min_score``, and the most unmatched boxes above that score. A retrained model that
finds fewer cars, or scatters more false boxes, fails here until its card says so."""

from __future__ import annotations

import json

import numpy as np
import pytest
from det6d_rt import zoo

NAME = "det6d_car_sim"
pytestmark = pytest.mark.skipif(
    NAME not in zoo.list() or zoo.path(NAME).parent != zoo.PACKAGE_DIR,
    reason="the package ships no det6d_car_sim artifact",
)


def _expected():
    return json.loads((zoo.PACKAGE_DIR / NAME / "expected.json").read_text())


def test_shipped_artifact_loads_with_checksums_and_fits_the_zoo_limit():
    from det6d_rt import Detector
    from det6d_rt.runtime.artifact import load_manifest

    folder = zoo.path(NAME)
    man = load_manifest(folder, verify_checksums=True)
    assert man["source"]["random_weights"] is False
    assert man["config"]["MODEL"]["NAME"] == "Det6D"
    assert max(f.stat().st_size for f in folder.rglob("*") if f.is_file()
               and "training" not in f.parts) < 12_000_000
    assert sum(f.stat().st_size for f in folder.iterdir() if f.is_file()) < 12_000_000
    det = Detector(NAME)
    assert det.path == folder and (folder / "README.md").is_file()


def test_shipped_model_finds_the_cards_cars_on_the_demo_scene():
    from det6d_rt import Detector
    from det6d_rt.demo import match_ground_truth
    from det6d_rt.sim.demo import load_demo_scene

    exp = _expected()["demo_scene"]
    s = load_demo_scene()
    cars = s.gt_names == "Car"
    res = Detector(NAME, num_threads=2).run(s.points, calib=s.calib, image_shape=s.image_shape)
    keep = res.scores >= exp["min_score"]
    boxes, scores = res.boxes[keep], res.scores[keep]
    m = match_ground_truth(boxes, scores, s.gt_boxes[cars], min_iou=exp["min_iou_bev"])
    found = sorted(int(j) for j in m[m >= 0])
    assert set(exp["found"]) <= set(found), (found, exp)
    assert int((m < 0).sum()) <= exp["max_unmatched"], (m, exp)
    # pitch and roll of the found cars: within the card's bound of the truth (rad)
    k = np.flatnonzero(m >= 0)
    g = s.gt_boxes[cars][m[k]]
    assert np.abs(boxes[k, 7] - g[:, 7]).max() <= exp["max_pitch_err"]
    assert np.abs(boxes[k, 8] - g[:, 8]).max() <= exp["max_roll_err"]
