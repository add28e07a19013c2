"""det6d-export: BN folding, graphs, manifest, CLI behaviour (random-weight checkpoints; no shared
data)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from helpers import child_env

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

ENV = child_env()  # the child imports the same det6d_rt as this process


@pytest.fixture(scope="module")
def random_ckpt(tmp_path_factory):
    from det6d_export.random_checkpoint import write_random_checkpoint

    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pth", seed=3)


@pytest.fixture(scope="module")
def exported(random_ckpt, tmp_path_factory):
    from det6d_export.exporter import export_artifact

    return export_artifact(
        random_ckpt, out=tmp_path_factory.mktemp("art") / "a", log=lambda s: None
    )


def test_fold_sequential_matches_conv_bn_relu(rng):
    """Folded layer == Conv1d → BatchNorm1d(eps 1e-5, eval) → ReLU in torch (float64)."""
    from det6d_export.checkpoint import fold_sequential

    seq = (
        torch.nn.Sequential(
            torch.nn.Conv1d(5, 7, 1, bias=False),
            torch.nn.BatchNorm1d(7),
            torch.nn.ReLU(),
            torch.nn.Conv1d(7, 2, 1, bias=True),
        )
        .double()
        .eval()
    )
    with torch.no_grad():
        bn = seq[1]
        bn.weight.uniform_(0.5, 1.5), bn.bias.uniform_(-0.3, 0.3)
        bn.running_mean.normal_(0, 0.3), bn.running_var.uniform_(0.5, 2.0)
    state = {f"m.{k}": v.numpy() for k, v in seq.state_dict().items()}
    layers = fold_sequential(state, "m", relu_last=False)
    assert [l.relu for l in layers] == [True, False]
    x = rng.normal(size=(11, 5))
    y = x
    for l in layers:
        y = y @ l.weight.T + l.bias
        y = np.maximum(y, 0) if l.relu else y
    with torch.no_grad():
        want = seq(torch.from_numpy(x.T[None].copy()))[0].numpy().T
    np.testing.assert_allclose(y, want, rtol=1e-12, atol=1e-12)


def test_manifest_and_graphs(exported, random_ckpt):
    from det6d_rt.runtime.artifact import SCHEMA_VERSION, sha256_file

    man = json.loads((exported / "manifest.json").read_text())
    assert man["schema_version"] == SCHEMA_VERSION
    assert man["format"] == "det6d_rt.artifact"
    assert man["source"]["config"] == "checkpoint"  # random checkpoints embed their config
    assert man["source"]["sha256"] == sha256_file(random_ckpt)
    assert man["config"]["MODEL"]["NAME"] == "Det6D"
    roles = {g["role"] for g in man["graphs"].values()}
    assert roles == {"sa_pre", "sa_mlp", "sa_post", "head_pre", "head_mlp", "head_post"}
    for name, g in man["graphs"].items():
        model = onnx.load(str(exported / g["file"]))
        onnx.checker.check_model(model)
        assert [i.name for i in model.graph.input] == g["inputs"]
        assert [o.name for o in model.graph.output] == g["outputs"]
        assert sha256_file(exported / g["file"]) == g["sha256"]
        for vi in list(model.graph.input):  # every row count is dynamic
            assert vi.type.tensor_type.shape.dim[0].dim_param, (name, vi.name)
        # BN folded: no BatchNormalization node anywhere
        assert all(n.op_type != "BatchNormalization" for n in model.graph.node)
    assert man["graphs"]["sa1_mlp"]["inputs"] == ["rows_0", "rows_1", "rows_2"]
    assert man["graphs"]["head_post"]["outputs"] == ["shared_features", "cls_logits", "reg_codes"]


def test_mlp_weights_are_the_graphs_initializers(exported):
    """The fused C++ op's weights (mlp_weights.npz) hold exactly the float32 values of the MLP
    graphs' Gemms; the SA graphs leave the per-centre terms to the runtime."""
    from onnx import numpy_helper

    from det6d_rt.runtime.artifact import sha256_file

    man = json.loads((exported / "manifest.json").read_text())
    mw = man["mlp_weights"]
    assert sha256_file(exported / mw["file"]) == mw["sha256"]
    assert mw["mlps"] == {g: [2, 2, 2] for g in ("sa0_mlp", "sa1_mlp", "sa2_mlp")} | {
        "head_mlp": [2, 2]
    }
    assert mw["center_terms"] == ["sa0_mlp", "sa1_mlp", "sa2_mlp"]
    z = np.load(exported / mw["file"])
    for g, counts in mw["mlps"].items():
        model = onnx.load(str(exported / man["graphs"][g]["file"]))
        inits = [numpy_helper.to_array(i) for i in model.graph.initializer]
        for s, n in enumerate(counts):
            for l in range(n):
                w, b = z[f"{g}.s{s}.l{l}.wt"], z[f"{g}.s{s}.l{l}.b"]
                assert w.dtype == np.float32 and b.shape == (w.shape[1],)
                assert any(i.shape == w.shape and np.array_equal(i, w) for i in inits), (g, s, l)
                assert any(i.shape == b.shape and np.array_equal(i, b) for i in inits), (g, s, l)
    for g in ("sa0_pre", "sa0_post", "sa1_post", "sa2_post"):
        assert not any("xyz_terms" in o for o in man["graphs"][g]["outputs"]), g
    assert z["sa1_mlp.s0.wx"].shape == (3, 64)


def test_graphs_match_unfolded_checkpoint(exported, random_ckpt):
    from det6d_export.verify import check_graphs

    res = check_graphs(exported, random_ckpt, log=lambda s: None)
    assert all(ok for *_, ok in res), [r for r in res if not r[3]]


def test_cli_default_out_and_progress(random_ckpt, tmp_path):
    ckpt = tmp_path / "model.pth"
    ckpt.write_bytes(random_ckpt.read_bytes())
    r = subprocess.run(
        [sys.executable, "-m", "det6d_export", str(ckpt), "--no-verify"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "[1/4]" in r.stdout and "[4/4]" in r.stdout
    assert (
        tmp_path / "model.det6d" / "manifest.json"
    ).is_file()  # default OUT: next to the checkpoint


def test_cli_errors(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "det6d_export", str(tmp_path / "missing.pth")],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1 and "missing.pth" in r.stderr and "not found" in r.stderr
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    r = subprocess.run(
        [sys.executable, "-m", "det6d_export", str(bad)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1 and "bad.pth" in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_without_torch_says_which_extra(tmp_path):
    code = (
        "import sys; sys.modules['torch'] = None; from det6d_export.cli import main; "
        f"sys.exit(main([{str(tmp_path / 'x.pth')!r}]))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "det6d-export: torch is not installed: pip install \".[export]\" (from a det6d_rt checkout)"
    ]


def test_mismatched_config_is_refused(random_ckpt, tmp_path):
    """A checkpoint whose widths disagree with the config gives one clear error naming the key."""
    from det6d_export.exporter import export_artifact

    from det6d_rt import config as cfgmod

    cfg = cfgmod.default_config().to_dict()
    cfg["MODEL"]["BACKBONE_3D"]["SA_CONFIG"]["MLPS"][0][0] = [16, 16, 48]
    import yaml

    path = tmp_path / "other.yaml"
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=r"backbone_3d\.SA_modules\.0\.mlps\.0"):
        export_artifact(random_ckpt, path, tmp_path / "out", log=lambda s: None)


def test_cli_random_weights_and_demo(tmp_path):
    out = tmp_path / "demo.det6d"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "det6d_export",
            "--random-weights",
            "7",
            "-o",
            str(out),
            "--no-verify",
        ],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "RANDOM-weight" in r.stdout
    man = json.loads((out / "manifest.json").read_text())
    assert man["source"]["random_weights"] is True and man["source"]["config"] == "checkpoint"
    from det6d_rt.data.synthetic import synthetic_scene

    scan = tmp_path / "scan.npy"
    np.save(scan, synthetic_scene(30000, seed=1))
    code = (
        "import sys; sys.modules['torch'] = None; from det6d_rt.runtime.__main__ import main; "
        "sys.exit(main(sys.argv[1:]))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(out), str(scan), "--repeats", "2", "--threads", "2"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "RANDOM weights" in r.stdout and "non-finite boxes dropped); latency median" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "det6d_export"], env=ENV, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2 and "CHECKPOINT or --random-weights" in r.stderr


def test_export_is_fp32_and_points_to_the_runtime_int8_mode(random_ckpt, exported, tmp_path):
    """The artifact is fp32; a reduced precision asked of the exporter names the runtime's mode."""
    from det6d_export.exporter import export_artifact

    assert json.loads((exported / "manifest.json").read_text())["precision"] == "fp32"
    for bad in ("int8-head", "bf16"):
        with pytest.raises(ValueError, match="precision: .*det6d-rt calibrate"):
            export_artifact(random_ckpt, out=tmp_path / "x", log=lambda s: None, precision=bad)
    assert not (tmp_path / "x").exists()


def test_checkpoint_without_config_is_resolved_as_load_model_does(tmp_path):
    """One rule for a checkpoint that embeds no config (config.default_for_weights): the exporter
    and det6d_rt.model.load_model pick the same shipped config from the weights."""
    import torch

    from det6d_export.checkpoint import load_checkpoint
    from det6d_export.plan import load_config
    from det6d_export.random_checkpoint import write_random_checkpoint

    from det6d_rt import config as C
    from det6d_rt.model import load_model

    for name in C.CONFIG_NAMES:
        path = write_random_checkpoint(tmp_path / f"{name}.pth", C.default_config(name).to_dict())
        obj = torch.load(path, weights_only=True)
        del obj["det6d_config"]  # an official-style checkpoint: weights only
        torch.save(obj, path)
        cfg, source = load_config(None, load_checkpoint(path))
        _, report = load_model(path, return_report=True)
        assert source == report.config_source == f"default:{name}"
        assert cfg == C.default_config(name)
