"""benchmarks/experiments.py (issue 12's runner): the five rows' configs and the flat-only training
folder. The training and evaluation it drives are det6d-train's and eval_zoo's, tested elsewhere."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import experiments  # noqa: E402


def _augs(cfg: dict):
    return cfg["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]


@pytest.mark.parametrize("row", sorted(experiments.ROWS))
def test_row_configs_validate_and_differ_only_where_the_table_says(row):
    from det6d_rt.config import from_dict

    cfg = experiments.row_config(row)
    from_dict(cfg)  # validates (errors name the key path)
    names = [a["NAME"] for a in _augs(cfg)]
    slope = [a for a in _augs(cfg) if a["NAME"] == "slope_augmentation"]
    spec = experiments.ROWS[row]
    if spec["slope_aug"] is None:
        assert not slope
    else:
        assert len(slope) == 1 and slope[0]["MODE"] == spec["slope_aug"]
        assert names.index("slope_augmentation") == names.index("gt_sampling") + 1
    bc = cfg["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]
    base = experiments._load(spec["base"])["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"][
        "BOX_CODER_CONFIG"]
    assert bc == {**base, **(spec["box_code"] or {})}
    # everything outside the augmentor list and the box code is the base config's
    strip = experiments.row_config(row)
    base_cfg = experiments._load(spec["base"])
    for c in (strip, base_cfg):
        del c["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]
        del c["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]
    assert strip == base_cfg


def test_rows_4_and_5_differ_in_the_slope_aug_only():
    c4, c5 = experiments.row_config(4), experiments.row_config(5)
    s4 = next(a for a in _augs(c4) if a["NAME"] == "slope_augmentation")
    s5 = next(a for a in _augs(c5) if a["NAME"] == "slope_augmentation")
    assert s4 != s5 and s5["MODE"] == "improved"
    for c in (c4, c5):
        c["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"] = [
            a for a in _augs(c) if a["NAME"] != "slope_augmentation"]
    assert c4 == c5


def test_flat_training_folder_keeps_flat_frames_only(tmp_path):
    src = tmp_path / "data" / "train"
    for sub in ("velodyne", "label_2", "calib", "scenes", "ImageSets"):
        (src / sub).mkdir(parents=True)
    kinds = {"000000": "flat", "000001": "slopes", "000002": "flat", "000003": "overpass"}
    for fid, kind in kinds.items():
        (src / "scenes" / f"{fid}.json").write_text(json.dumps({"terrain_kind": kind}))
    (src / "ImageSets" / "train.txt").write_text("".join(f"{i}\n" for i in kinds))
    out = experiments.flat_training_folder(tmp_path / "data", tmp_path / "runs")
    assert (out / "ImageSets" / "train.txt").read_text().split() == ["000000", "000002"]
    assert (out / "velodyne").resolve() == (src / "velodyne").resolve()
    # made once: a second call keeps the folder as it is
    (src / "scenes" / "000001.json").write_text(json.dumps({"terrain_kind": "flat"}))
    experiments.flat_training_folder(tmp_path / "data", tmp_path / "runs")
    assert (out / "ImageSets" / "train.txt").read_text().split() == ["000000", "000002"]


def test_step_hours_counts_each_iteration_once(tmp_path):
    """A resumed run logs again the iterations after its checkpoint: the last record of each
    counts, records without a step time (evaluations) do not."""
    recs = [{"it": 1, "step_s": 1000.0, "load_s": 100.0}, {"it": 2, "step_s": 2000.0},
            {"it": 2, "step_s": 1800.0, "load_s": 0.0},  # resumed: iteration 2 again
            {"epoch": 0, "eval": {"ap": 1.0}}]
    (tmp_path / "log.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    assert experiments.step_hours(tmp_path) == pytest.approx((1100.0 + 1800.0) / 3600)
    assert experiments.step_hours(tmp_path / "missing") is None
