"""Fused-only artifacts (``det6d-export --no-mlp-graphs``, what the model zoo ships: the per-neighbour
MLP weights and the post graphs' layers once, in mlp_weights.npz, no ONNX copy of them) and the
verifier's tolerance for NMS score ties."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
from det6d_rt.runtime import ArtifactError
from helpers import random_artifact

MLPS = ("sa0_mlp", "sa1_mlp", "sa2_mlp", "head_mlp")
POSTS = ("sa0_post", "sa1_post", "sa2_post", "head_post")
DENSE = ("sa0_pre",) + POSTS  # the graphs runtime/dense.py runs from mlp_weights


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from det6d_export.exporter import export_artifact

    root = tmp_path_factory.mktemp("fused_only")
    full = random_artifact(root, seed=6, name="full")
    lean = export_artifact(root / "random.pth", out=root / "lean", log=lambda s: None,
                           mlp_graphs=False)
    return root / "random.pth", full, lean


def _copy(artifact, tmp_path):
    """A copy of `artifact` to break."""
    bad = tmp_path / "bad"
    shutil.copytree(artifact, bad)
    return bad


def _arrays(artifact):
    with np.load(artifact / "mlp_weights.npz") as z:
        return {k: z[k] for k in z.files}


def _size(folder, skip=()):
    return sum(f.stat().st_size for f in folder.iterdir() if f.name not in skip)


def test_fused_only_artifact_leaves_out_the_mlp_graphs(artifacts):
    _, full, lean = artifacts
    man = json.loads((lean / "manifest.json").read_text())
    assert sorted(man["mlp_weights"]["fused_only"]) == sorted(MLPS)
    assert sorted(man["mlp_weights"]["dense_only"]) == sorted(DENSE)
    assert not set(MLPS + DENSE) & set(man["graphs"]) and not any(
        (lean / f"{g}.onnx").exists() for g in MLPS + DENSE)
    saved = sum((full / f"{g}.onnx").stat().st_size for g in MLPS + DENSE)
    m = ("manifest.json",)  # the manifests differ by the graph entries only
    assert _size(full, m) - _size(lean, m) == saved and _size(lean) < 12_000_000 < _size(full)


def test_fused_only_gives_the_full_artifacts_detections(artifacts, rng):
    from det6d_rt import Detector
    from det6d_rt.data.synthetic import synthetic_scene

    _, full, lean = artifacts
    pts = synthetic_scene(30000, seed=2)
    a = Detector(lean, num_threads=1)
    assert all(a.backends[g] == "c++ fused" for g in MLPS)
    assert all(a.backends[g] == "c++ dense" for g in DENSE)
    ra = a.run(pts)
    # the post layers: the dense form of the fused op here, onnxruntime's Gemms for the full
    # artifact (the same float32 weights, other summation orders)
    b = Detector(full, num_threads=1)
    assert all(b.backends.get(g) is None for g in DENSE)
    for g in DENSE:  # the dense stages name their outputs as the graphs do, in the graphs' order
        assert a._dense[g].output_names() == b._outputs[g], g
    rb = b.run(pts)
    assert len(ra) == len(rb) > 0
    np.testing.assert_allclose(ra.scores, rb.scores, atol=1e-5)
    np.testing.assert_allclose(ra.boxes, rb.boxes, atol=1e-3)
    # stage by stage, with the full artifact's sampling replayed: the post outputs agree
    got = a.run_with_intermediates(pts)[1]
    want = b.run_with_intermediates(pts)[1]
    for key in ("sa0_features", "sa1_conf_logits", "sa2_features", "vote_xyz",
                "head_cls_logits", "head_reg_codes"):
        if key in want:
            scale = max(1.0, float(np.abs(want[key]).max()))
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-4 * scale,
                                       err_msg=key)
    with pytest.raises(ValueError, match=r"fused_mlp: 'none' would run .*fused-only"):
        Detector(lean, fused_mlp="none")
    with pytest.raises(ValueError, match="fused-only"):
        Detector(lean, fused_mlp={"sa0_mlp"})


def test_fused_only_manifest_errors(artifacts, tmp_path):
    from det6d_rt.runtime.artifact import load_manifest

    _, _, lean = artifacts
    bad = _copy(lean, tmp_path)
    man = json.loads((bad / "manifest.json").read_text())
    man["mlp_weights"]["fused_only"] = ["sa0_post"]  # has an ONNX file, holds no MLP weights
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ArtifactError, match=r"fused_only' lists 'sa0_post', which must be in"):
        load_manifest(bad)
    man["mlp_weights"]["fused_only"] = "head_mlp"
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ArtifactError, match=r"fused_only' must be a list of graph names"):
        load_manifest(bad)
    man["mlp_weights"]["fused_only"] = ["sa0_mlp", "sa1_mlp", "sa2_mlp"]  # head_mlp: no file
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ArtifactError, match=r"'graphs.head_mlp' is missing"):
        from det6d_rt import Detector

        Detector(bad)


def test_dense_only_manifest_errors(artifacts, tmp_path):
    from det6d_rt import Detector
    from det6d_rt.runtime.artifact import load_manifest

    _, _, lean = artifacts
    bad = _copy(lean, tmp_path)
    good = json.loads((bad / "manifest.json").read_text())

    def write(edit):
        man = json.loads(json.dumps(good))
        edit(man["mlp_weights"])
        (bad / "manifest.json").write_text(json.dumps(man))

    write(lambda mw: mw.__setitem__("dense_only", ["head_pre"]))  # an ONNX file, no dense entry
    with pytest.raises(ArtifactError, match=r"dense_only' lists 'head_pre', which must be in"):
        load_manifest(bad)
    write(lambda mw: mw["dense"]["sa1_post"].__setitem__("agg", {"layers": 0, "relu_last": True}))
    with pytest.raises(ArtifactError, match=r"dense.sa1_post.agg' must be"):
        load_manifest(bad)
    write(lambda mw: mw["dense"]["sa1_post"]["next"].__setitem__("split", [1, 2]))
    with pytest.raises(ArtifactError, match=r"sa1_post.next': split widths \[1, 2\] do not sum"):
        Detector(bad)
    write(lambda mw: mw["dense"]["head_post"].__setitem__("cls", {"layers": 5, "relu_last": False}))
    with pytest.raises(ArtifactError, match=r"head_post.cls': array 'head_post.cls.l2.wt'"):
        Detector(bad)
    write(lambda mw: mw["dense"]["head_post"].pop("reg"))
    with pytest.raises(ArtifactError, match=r"head_post': block 'reg' is missing"):
        Detector(bad)

    def foreign(mw):  # an entry (and no-file listing) for a graph the dense stages do not run
        mw["dense"]["sa1_mlp"] = {"agg": {"layers": 1, "relu_last": True}}
        mw["dense_only"].append("sa1_mlp")

    write(foreign)
    with pytest.raises(ArtifactError, match=r"dense.sa1_mlp': not a graph this runtime runs"):
        Detector(bad)


def test_dense_only_head_widths_are_checked_against_the_config(artifacts, tmp_path):
    from det6d_rt import Detector

    _, _, lean = artifacts
    bad = _copy(lean, tmp_path)
    arrays = _arrays(bad)
    last = max(int(k.split(".l")[1].split(".")[0]) for k in arrays if k.startswith("head_post.cls."))
    arrays[f"head_post.cls.l{last}.wt"] = np.concatenate([arrays[f"head_post.cls.l{last}.wt"]] * 2,
                                                         axis=1)
    arrays[f"head_post.cls.l{last}.b"] = np.concatenate([arrays[f"head_post.cls.l{last}.b"]] * 2)
    np.savez(bad / "mlp_weights.npz", **arrays)
    with pytest.raises(ArtifactError, match=r"output 'cls_logits' of graph 'head_post' has 2 "
                                             r"columns, expected 1"):
        Detector(bad, verify_checksums=False)


def test_verifier_checks_the_fused_only_weights(artifacts, tmp_path):
    from det6d_export.verify import check_graphs

    ckpt, _, lean = artifacts
    res = check_graphs(lean, ckpt, log=lambda s: None)
    names = [r[0] for r in res]
    assert all(any(n.startswith(g + ".values_") for n in names) for g in MLPS)
    assert {"sa0_post.features", "sa2_post.vote_xyz", "head_post.reg_codes"} <= set(names)
    assert all(ok for *_, ok in res)
    # a changed weight in mlp_weights.npz is caught (checksums off: the weights themselves)
    bad = _copy(lean, tmp_path)
    arrays = _arrays(bad)
    arrays["sa2_mlp.s1.l0.wt"] = arrays["sa2_mlp.s1.l0.wt"] * 1.01
    np.savez(bad / "mlp_weights.npz", **arrays)
    man = json.loads((bad / "manifest.json").read_text())
    from det6d_rt.runtime.artifact import sha256_file

    man["mlp_weights"]["sha256"] = sha256_file(bad / "mlp_weights.npz")
    (bad / "manifest.json").write_text(json.dumps(man))
    res = dict((r[0], r[3]) for r in check_graphs(bad, ckpt, log=lambda s: None))
    assert not res["sa2_mlp.values_1"] and res["sa2_mlp.values_0"]
    # and so is a changed post layer
    arrays["sa2_mlp.s1.l0.wt"] = arrays["sa2_mlp.s1.l0.wt"] / 1.01
    arrays["head_post.reg.l0.wt"] = arrays["head_post.reg.l0.wt"] * 1.01
    np.savez(bad / "mlp_weights.npz", **arrays)
    man["mlp_weights"]["sha256"] = sha256_file(bad / "mlp_weights.npz")
    (bad / "manifest.json").write_text(json.dumps(man))
    res = dict((r[0], r[3]) for r in check_graphs(bad, ckpt, log=lambda s: None))
    assert res["head_post.shared_features"] and not res["head_post.reg_codes"]


def test_kept_sets_differing_by_score_ties_are_accepted():
    from det6d_export.verify import SCORE_ATOL, _kept_sets_tied

    boxes = np.arange(4 * 9, dtype=np.float32).reshape(4, 9)
    ref = {"final_scores": np.array([0.9, 0.5, 0.143, 0.1]), "final_boxes": boxes}
    # runtime kept candidate 7 instead of 5: both scored 0.143 up to 3e-8
    out = SimpleNamespace(scores=np.array([0.9, 0.5, 0.143 + 3e-8, 0.1]), boxes=boxes.copy())
    ok, n, a, s = _kept_sets_tied(out, ref, np.array([1, 2, 7, 9]), np.array([1, 2, 5, 9]))
    assert ok and n == 2 and a == 0.0 and s < SCORE_ATOL
    # a box kept by one side only whose score no box of the other side has: a real difference
    out.scores[2] = 0.3
    assert not _kept_sets_tied(out, ref, np.array([1, 2, 7, 9]), np.array([1, 2, 5, 9]))[0]
    # one more box on one side: not a tie
    assert not _kept_sets_tied(out, ref, np.array([1, 2, 7, 9]), np.array([1, 2, 9]))[0]
    # the boxes both sides kept must still agree
    out.scores[2] = 0.143
    out.boxes[0, 0] += 1.0
    assert not _kept_sets_tied(out, ref, np.array([1, 2, 7, 9]), np.array([1, 2, 5, 9]))[0]
