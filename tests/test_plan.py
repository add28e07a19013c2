"""The resolved pipeline plan: what det6d-export writes as the manifest's ``pipeline``.

``fixtures/manifest_schema1_pipelines.json`` holds, for the shipped configs and the box-code
variants, the ``config`` and ``pipeline`` fields that the schema-1 exporter wrote before the plan
became one typed definition (captured from that code). Manifests already written must keep loading:
the plan derived from each config must still be that pipeline, field for field.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from det6d_rt import config as C

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "manifest_schema1_pipelines.json"
OLD = json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("name", sorted(OLD))
def test_plan_is_the_schema1_pipeline(name):
    old = OLD[name]
    assert C.from_dict(old["config"]).plan().to_manifest() == old["pipeline"]


@pytest.mark.parametrize("name", sorted(OLD))
def test_one_description(name):
    """The typed plan is built from the config's own resolved views (no second reading of the
    yaml keys), and its box code is the config section's."""
    cfg = C.from_dict(OLD[name]["config"])
    plan = cfg.plan()
    for i, layer in enumerate(plan.layers):
        assert layer.samplers == tuple(cfg.samplers(i)) and layer.scales == tuple(cfg.scales(i))
        assert layer.confidence == cfg.has_confidence(i)
    assert plan.head.scales == tuple(cfg.head_scales())
    assert plan.box_coder == cfg.coder and plan.box_code == cfg.coder.to_code()
    assert plan.post.nms_thresh == cfg.post.nms_config.nms_thresh
    # the manifest's coder fields: the 6D roll key only when a roll column exists
    coder = plan.to_manifest()["box_coder"]
    assert ("roll" in coder) == (plan.box_code.roll == "direct")


def test_plan_of_the_default_det6d_config():
    plan = C.default_config("det6d_car").plan()
    assert [len(l.samplers) for l in plan.layers] == [1, 2, 2]
    assert [s.method for s in plan.layers[1].samplers] == ["s-fps", "d-fps"]
    assert (plan.layers[0].graphs.pre, plan.layers[2].graphs.post) == ("sa0_pre", "sa2_post")
    assert plan.layers[1].graphs.pre is None
    assert plan.vote.sample_range == (0, 256) and plan.vote.max_translation == (3.0, 3.0, 2.0)
    assert [(s.r_in, s.r_out, s.k) for s in plan.head.scales] == [(0.0, 4.8, 48), (0.0, 6.4, 64)]
    assert plan.box_code.code_size == 32 and plan.feature_channels == 1


FIXTURE_ARTIFACT = FIXTURE.parent / "schema1_tiny.det6d"


def test_artifact_of_the_schema1_exporter_still_runs():
    """``fixtures/schema1_tiny.det6d``: a tiny direct pitch + roll model (det6d_car_sim's code,
    1024 points, random weights, score threshold 0) exported by the schema-1 exporter before the
    plan became typed, with the outputs that code's Detector gave on the cloud below
    (``schema1_tiny.det6d_outputs.npz``). Today's Detector loads it and gives the same outputs
    (bit for bit on the machine that made it; float tolerance for other CPUs' summation order)."""
    pytest.importorskip("onnxruntime")
    from det6d_rt import Detector

    want = dict(np.load(FIXTURE.parent / "schema1_tiny.det6d_outputs.npz"))
    rng = np.random.default_rng(0)
    n = 3000
    pts = np.column_stack([rng.uniform(0, 70, n), rng.uniform(-40, 40, n), rng.uniform(-3, 1, n),
                           rng.uniform(0, 1, n)]).astype(np.float32)
    det = Detector(FIXTURE_ARTIFACT, num_threads=1)
    assert det.box_code.pitch == "direct" and det.box_code.roll == "direct"
    out, rec = det.run_with_intermediates(pts)
    for i in range(3):
        np.testing.assert_array_equal(rec[f"sa{i}_sample_idx"], want[f"sa{i}_sample_idx"])
    for k in ("vote_xyz", "head_reg_codes", "head_box_preds"):
        np.testing.assert_allclose(rec[k], want[k], rtol=1e-4, atol=1e-5, err_msg=k)
    np.testing.assert_array_equal(rec["final_point_indices"], want["final_point_indices"])
    np.testing.assert_array_equal(out.labels, want["labels"])
    np.testing.assert_allclose(out.boxes, want["boxes"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.scores, want["scores"], rtol=1e-4, atol=1e-6)
    assert len(out) == len(want["boxes"]) > 0 and np.count_nonzero(out.boxes[:, 8]) == len(out)
