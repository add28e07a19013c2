"""Model configuration in OpenPCDet yaml vocabulary: typed, frozen, validated (numpy, no torch).

One yaml file (``configs/det6d_car.yaml`` style) describes the Det6D, 3DSSD+SASA and plain 3DSSD
variants. :func:`from_yaml` / :func:`from_dict` parse it into frozen dataclasses,
:meth:`Det6DConfig.to_dict` writes it back (``from_dict(c.to_dict()) == c``),
:meth:`Det6DConfig.hash` is a stable sha256 of the canonical form, and :meth:`Det6DConfig.validate`
rejects every key or shape the model cannot build, with
the key path in the message, e.g.::

    MODEL.BACKBONE_3D.SA_CONFIG.MLPS[1]: expected 3 scales to match RADIUS, got 2

Keys follow OpenPCDet exactly (see :data:`VOCABULARY`, the one table of every key we read, its type,
default and meaning). Training-only sections we do not interpret (``DATA_AUGMENTOR``,
``LOSS_CONFIG``, ``OPTIMIZATION``) are kept verbatim so a round trip loses nothing; any other
unknown key is an error. ``_BASE_CONFIG_`` includes are refused (inline them): a config must be one
self-contained unit.

The resolved form is :meth:`Det6DConfig.plan` (:class:`Plan`: samplers, scales, vote, head, the
box coder with its :class:`~det6d_rt.box_code.BoxCode`, post-processing), the one description of
the pipeline that the PyTorch model, ``det6d-export`` (the manifest's ``pipeline`` field is
``Plan.to_manifest()``) and the runtime read; it is built from the resolved helpers
:meth:`Det6DConfig.samplers`, :meth:`Det6DConfig.scales`, :meth:`Det6DConfig.head_scales` (and
:meth:`Det6DConfig.channels` / :meth:`Det6DConfig.head_channels` give the MLP widths).
:func:`default_for_weights` picks the shipped config for a checkpoint that embeds none. pyyaml is
imported only when yaml text is parsed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple, Union

from .box_code import ROLL_MODES, BoxCode

__all__ = [
    "ConfigError",
    "VOCABULARY",
    "Opaque",
    "SAConfig",
    "BackboneConfig",
    "VoteConfig",
    "HeadSAConfig",
    "BoxCoderConfig",
    "TargetConfig",
    "PointHeadConfig",
    "NMSConfig",
    "PostProcessingConfig",
    "ModelConfig",
    "FeatureEncoding",
    "DataConfig",
    "Det6DConfig",
    "Sampler",
    "Scale",
    "LayerChannels",
    "GraphNames",
    "LayerPlan",
    "VotePlan",
    "HeadPlan",
    "PostPlan",
    "Plan",
    "from_yaml",
    "from_dict",
    "default_config",
    "default_for_weights",
    "config_path",
    "CONFIG_NAMES",
]

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
CONFIG_NAMES = ("det6d_car", "3dssd_sasa_car", "3dssd_car")

SAMPLE_METHODS = ("d-fps", "s-fps", "f-fps")
MODEL_NAMES = ("Det6D", "3DSSD")
HEAD_NAMES = ("PointHeadBox6DVote", "PointHeadVote")
NMS_TYPES = ("nms_gpu",)


class ConfigError(ValueError):
    """A config key is unknown, has the wrong type, or describes a model that cannot be built."""


_REQUIRED = object()


# --------------------------------------------------------------------------------------------------
# converters: (value, path) -> typed value; each raises ConfigError naming `path`


def _err(path: str, msg: str) -> ConfigError:
    return ConfigError(f"{path}: {msg}")


def _int(v, path):
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer():
            return int(v)
        raise _err(path, f"expected an integer, got {v!r}")
    return int(v)


def _float(v, path):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(path, f"expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise _err(path, f"expected a finite number, got {v!r}")
    return f


def _bool(v, path):
    if not isinstance(v, bool):
        raise _err(path, f"expected true/false, got {v!r}")
    return v


def _str(v, path):
    if not isinstance(v, str):
        raise _err(path, f"expected a string, got {v!r}")
    return v


def _opt(conv):
    def f(v, path):
        return None if v is None else conv(v, path)
    return f


def _list(conv, length: Optional[int] = None):
    def f(v, path):
        if not isinstance(v, (list, tuple)):
            raise _err(path, f"expected a list, got {v!r}")
        if length is not None and len(v) != length:
            raise _err(path, f"expected {length} values, got {len(v)}")
        return tuple(conv(x, f"{path}[{i}]") for i, x in enumerate(v))
    return f


@dataclass(frozen=True)
class Opaque:
    """A section kept verbatim (training only) as canonical JSON text, so it stays hashable."""

    text: str

    @staticmethod
    def of(value) -> "Opaque":
        return Opaque(json.dumps(value, sort_keys=False))

    def value(self):
        return json.loads(self.text)


def _opaque(v, path):
    try:
        return Opaque.of(v)
    except (TypeError, ValueError) as e:
        raise _err(path, f"cannot be stored ({e})") from None


def _key(key: str, conv: Callable, default=_REQUIRED, doc: str = ""):
    """A dataclass field read from yaml key `key` with converter `conv`."""
    meta = {"key": key, "conv": conv, "doc": doc}
    if default is _REQUIRED:
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default")
    return field(default=default, metadata=meta)


def _section(cls):
    def f(v, path):
        return _parse(cls, v, path)
    f.section = cls  # type: ignore[attr-defined]
    return f


def _parse(cls, d, path: str):
    if not isinstance(d, dict):
        raise _err(path, f"expected a mapping, got {d!r}")
    if "_BASE_CONFIG_" in d:
        raise _err(f"{path}._BASE_CONFIG_".lstrip("."),
                   "includes are not supported; inline the base config (one self-contained file)")
    kwargs = {}
    known = {}
    for f in dataclasses.fields(cls):
        if "key" in f.metadata:  # fields without a yaml key are filled by the parent section
            known[f.metadata["key"]] = f
    for k in d:
        if k not in known:
            names = ", ".join(sorted(known))
            raise _err(_join(path, str(k)), f"unknown key (known here: {names})")
    for key, f in known.items():
        p = _join(path, key)
        if key in d:
            kwargs[f.name] = f.metadata["conv"](d[key], p)
        elif f.default is dataclasses.MISSING:
            raise _err(p, "required key is missing")
    return cls(**kwargs)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _dump(obj) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None or "key" not in f.metadata:
            continue
        out[f.metadata["key"]] = _dump_value(v)
    return out


def _dump_value(v):
    if isinstance(v, Opaque):
        return v.value()
    if dataclasses.is_dataclass(v):
        return _dump(v)
    if isinstance(v, tuple):
        return [_dump_value(x) for x in v]
    return v


# --------------------------------------------------------------------------------------------------
# sections


@dataclass(frozen=True)
class SAConfig:
    """``MODEL.BACKBONE_3D.SA_CONFIG``: one entry per SA layer in every list."""

    npoint_list: Tuple[Tuple[int, ...], ...] = _key(
        "NPOINT_LIST", _list(_list(_int)), doc="points drawn by each sampler of each layer")
    sample_range_list: Tuple[Tuple[Tuple[int, int], ...], ...] = _key(
        "SAMPLE_RANGE_LIST", _list(_list(_list(_int, 2))),
        doc="[start, stop) slice of the layer's input per sampler")
    sample_method_list: Tuple[Tuple[str, ...], ...] = _key(
        "SAMPLE_METHOD_LIST", _list(_list(_str)), doc="d-fps | s-fps | f-fps per sampler")
    radius: Tuple[Tuple[float, ...], ...] = _key(
        "RADIUS", _list(_list(_float)),
        doc="outer radius per scale (inner = previous radius if dilated)")
    nsample: Tuple[Tuple[int, ...], ...] = _key(
        "NSAMPLE", _list(_list(_int)), doc="neighbours kept per scale")
    mlps: Tuple[Tuple[Tuple[int, ...], ...], ...] = _key(
        "MLPS", _list(_list(_list(_int))), doc="per-scale shared MLP widths (input width implied)")
    aggregation_mlps: Optional[Tuple[Tuple[int, ...], ...]] = _key(
        "AGGREGATION_MLPS", _opt(_list(_list(_int))), None,
        "per-layer MLP on the concatenated scales ([] = none)")
    confidence_mlps: Optional[Tuple[Tuple[int, ...], ...]] = _key(
        "CONFIDENCE_MLPS", _opt(_list(_list(_int))), None,
        "per-layer confidence MLP hidden widths (+ a 1-channel conv); [] = no confidence")
    weight_gamma: float = _key(
        "WEIGHT_GAMMA", _float, 1.0, "S-FPS weight exponent / F-FPS feature weight")
    dilated_radius_group: bool = _key(
        "DILATED_RADIUS_GROUP", _bool, False, "shells [r_{s-1}, r_s) instead of balls [0, r_s)")
    use_xyz: bool = _key(
        "USE_XYZ", _bool, True, "prepend [dx, dy, dz] to grouped features (must be true)")
    skip_connection: bool = _key("SKIP_CONNECTION", _bool, False, "not supported (must be false)")


@dataclass(frozen=True)
class BackboneConfig:
    """``MODEL.BACKBONE_3D``."""

    name: str = _key("NAME", _str, doc="PointNet2FSMSG")
    sa_config: SAConfig = _key("SA_CONFIG", _section(SAConfig))


@dataclass(frozen=True)
class VoteConfig:
    """``MODEL.POINT_HEAD.VOTE_CONFIG``."""

    vote_fc: Tuple[int, ...] = _key(
        "VOTE_FC", _list(_int), doc="hidden widths of the vote MLP (then 3)")
    max_translation_range: Tuple[float, float, float] = _key(
        "MAX_TRANSLATION_RANGE", _list(_float, 3), doc="vote offsets clamped to ±this, metres")


@dataclass(frozen=True)
class HeadSAConfig:
    """``MODEL.POINT_HEAD.SA_CONFIG``: plain balls around the vote points."""

    radius: Tuple[float, ...] = _key("RADIUS", _list(_float), doc="ball radius per scale")
    nsample: Tuple[int, ...] = _key("NSAMPLE", _list(_int), doc="neighbours per scale")
    mlps: Tuple[Tuple[int, ...], ...] = _key("MLPS", _list(_list(_int)), doc="per-scale MLP widths")


@dataclass(frozen=True)
class BoxCoderConfig:
    """``MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER_CONFIG`` (with the coder name), in yaml keys.

    :meth:`to_code` resolves it to the :class:`det6d_rt.box_code.BoxCode` the decoders take;
    ``code_size`` and :meth:`layout` come from that resolved form.

    PointBinResidualCoder (3DSSD / SASA): ``[dxyz 3, log dims 3, bin logits B, bin residuals B]``.
    PointBinResidual6DCoder (Det6D) adds the pitch: ground_aware → ``[slope logit, residual]``
    (ry = −threshold − factor·res, or ±factor·res with ``minus``), else one directly regressed ry.
    """

    name: str = "PointBinResidual6DCoder"
    use_mean_size: bool = _key(
        "use_mean_size", _bool, False, "scale offsets/dims by per-class mean sizes")
    mean_size: Optional[Tuple[Tuple[float, float, float], ...]] = _key(
        "mean_size", _opt(_list(_list(_float, 3))), None, "per-class (dx, dy, dz), use_mean_size")
    angle_bin_num: int = _key("angle_bin_num", _int, 12, "yaw bins over 2π")
    ground_aware: bool = _key(
        "ground_aware", _bool, True, "6D coder: slope classification + residual")
    threshold: float = _key("threshold", _float, 10.0, "6D coder: slope threshold, degrees")
    factor: float = _key("factor", _float, 45.0, "6D coder: pitch residual scale, degrees")
    minus: bool = _key("minus", _bool, False, "6D coder: |ry| > threshold, ry = factor·res variant")
    roll: str = _key("roll", _str, "none", "6D coder, our extension: 'direct' adds one regressed "
                     "roll column (radians) after the pitch block; the official coder has none")
    pred_velo: bool = _key(
        "pred_velo", _bool, False, "velocity outputs (not supported: must be false)")

    @property
    def is_6d(self) -> bool:
        return self.name == "PointBinResidual6DCoder"

    @property
    def pitch(self) -> str:
        """The pitch rule these keys select (:data:`det6d_rt.box_code.PITCH_MODES`)."""
        return self.code.pitch

    def to_code(self) -> BoxCode:
        """This section resolved to a :class:`det6d_rt.box_code.BoxCode`, the form the numpy and
        C++ decoders take (columns and decode rule; threshold / factor stay in degrees).

        A BoxCode has no mean-size scaling and no velocity: ValueError if either is on (the torch
        decoder of :mod:`det6d_rt.model` reads the mean sizes from this section).
        """
        if self.use_mean_size:
            raise ValueError("use_mean_size: expected False for a BoxCode (no mean-size scaling), "
                             "got True")
        if self.pred_velo:
            raise ValueError("pred_velo: expected False (velocity is not supported), got True")
        return self.code

    @property
    def code(self) -> BoxCode:
        """The resolved columns and pitch / roll rules, whatever ``use_mean_size`` (it scales
        values, not columns): what the torch coder reads, with the mean sizes from here. The keys
        map to the rules in :meth:`BoxCode.from_keys` (the one mapping)."""
        return BoxCode.from_keys(
            self.name, angle_bin_num=self.angle_bin_num, ground_aware=self.ground_aware,
            minus=self.minus, threshold=self.threshold, factor=self.factor, roll=self.roll)

    def _code(self) -> BoxCode:
        return self.code

    @property
    def code_size(self) -> int:
        return self.code.code_size

    @property
    def bin_size(self) -> float:
        """Yaw bin width, radians."""
        return self.code.bin_size

    def layout(self) -> Dict[str, Tuple[int, int]]:
        """Column slices of the code: name → (start, stop)."""
        return self.code.layout()


def _coder_cfg(v, path):
    return _parse(BoxCoderConfig, v, path)


@dataclass(frozen=True)
class TargetConfig:
    """``MODEL.POINT_HEAD.TARGET_CONFIG`` (training targets + the box coder)."""

    box_coder: str = _key("BOX_CODER", _str, doc="PointBinResidual6DCoder | PointBinResidualCoder")
    box_coder_config: BoxCoderConfig = _key("BOX_CODER_CONFIG", _coder_cfg, doc="coder arguments")
    vote_extra_width: Optional[Tuple[float, float, float]] = _key(
        "VOTE_EXTRA_WIDTH", _opt(_list(_float, 3)), None, "training: box growth for vote targets")
    assign_method: Optional[str] = _key(
        "ASSIGN_METHOD", _opt(_str), None, "training: target assignment")
    gt_central_radius: Optional[float] = _key("GT_CENTRAL_RADIUS", _opt(_float), None, "training")

    @property
    def coder(self) -> BoxCoderConfig:
        """The coder config with its name filled in from ``BOX_CODER``."""
        return dataclasses.replace(self.box_coder_config, name=self.box_coder)


@dataclass(frozen=True)
class PointHeadConfig:
    """``MODEL.POINT_HEAD``."""

    name: str = _key("NAME", _str, doc="PointHeadBox6DVote | PointHeadVote")
    sample_range: Tuple[int, int] = _key(
        "SAMPLE_RANGE", _list(_int, 2), doc="vote candidates = last SA points [a, b)")
    vote_config: VoteConfig = _key("VOTE_CONFIG", _section(VoteConfig))
    sa_config: HeadSAConfig = _key("SA_CONFIG", _section(HeadSAConfig))
    shared_fc: Tuple[int, ...] = _key(
        "SHARED_FC", _list(_int), doc="shared FC widths after the head SA")
    cls_fc: Tuple[int, ...] = _key(
        "CLS_FC", _list(_int), doc="cls MLP hidden widths (then num_class)")
    reg_fc: Tuple[int, ...] = _key(
        "REG_FC", _list(_int), doc="reg MLP hidden widths (then code_size)")
    target_config: TargetConfig = _key("TARGET_CONFIG", _section(TargetConfig))
    class_agnostic: bool = _key("CLASS_AGNOSTIC", _bool, False)
    use_bn: bool = _key("USE_BN", _bool, True, "must be true (official layout)")
    loss_config: Optional[Opaque] = _key(
        "LOSS_CONFIG", _opaque, None, "training only, kept verbatim")


@dataclass(frozen=True)
class NMSConfig:
    """``MODEL.POST_PROCESSING.NMS_CONFIG``."""

    multi_classes_nms: bool = _key(
        "MULTI_CLASSES_NMS", _bool, False, "must be false (class-agnostic NMS)")
    nms_type: str = _key("NMS_TYPE", _str, "nms_gpu", "nms_gpu = rotated BEV IoU")
    nms_thresh: float = _key(
        "NMS_THRESH", _float, 0.01, "drop a box whose IoU with a kept box is > this")
    nms_pre_maxsize: int = _key("NMS_PRE_MAXSIZE", _int, 4096, "top-k by score before NMS")
    nms_post_maxsize: int = _key("NMS_POST_MAXSIZE", _int, 500, "at most this many kept")


@dataclass(frozen=True)
class PostProcessingConfig:
    """``MODEL.POST_PROCESSING``."""

    score_thresh: float = _key("SCORE_THRESH", _float, 0.1, "sigmoid score ≥ this survives")
    nms_config: NMSConfig = _key("NMS_CONFIG", _section(NMSConfig), NMSConfig())
    output_raw_score: bool = _key("OUTPUT_RAW_SCORE", _bool, False, "must be false")
    recall_thresh_list: Optional[Tuple[float, ...]] = _key(
        "RECALL_THRESH_LIST", _opt(_list(_float)), None, "eval")
    eval_metric: Optional[str] = _key("EVAL_METRIC", _opt(_str), None, "eval")


@dataclass(frozen=True)
class ModelConfig:
    """``MODEL``."""

    name: str = _key("NAME", _str, doc="Det6D | 3DSSD")
    backbone_3d: BackboneConfig = _key("BACKBONE_3D", _section(BackboneConfig))
    point_head: PointHeadConfig = _key("POINT_HEAD", _section(PointHeadConfig))
    post_processing: PostProcessingConfig = _key(
        "POST_PROCESSING", _section(PostProcessingConfig), PostProcessingConfig())


@dataclass(frozen=True)
class FeatureEncoding:
    """``DATA_CONFIG.POINT_FEATURE_ENCODING``."""

    encoding_type: str = _key("encoding_type", _str, "absolute_coordinates_encoding")
    used_feature_list: Tuple[str, ...] = _key(
        "used_feature_list", _list(_str), ("x", "y", "z", "intensity"))
    src_feature_list: Tuple[str, ...] = _key(
        "src_feature_list", _list(_str), ("x", "y", "z", "intensity"))


@dataclass(frozen=True)
class DataConfig:
    """``DATA_CONFIG``: what the preprocessing needs, plus the training sections kept verbatim."""

    point_cloud_range: Tuple[float, ...] = _key(
        "POINT_CLOUD_RANGE", _list(_float, 6),
        doc="[x_min, y_min, z_min, x_max, y_max, z_max]; x/y crop")
    dataset: Optional[str] = _key("DATASET", _opt(_str), None)
    data_path: Optional[str] = _key("DATA_PATH", _opt(_str), None)
    fov_points_only: bool = _key(
        "FOV_POINTS_ONLY", _bool, False, "keep only points in the camera image")
    point_feature_encoding: FeatureEncoding = _key(
        "POINT_FEATURE_ENCODING", _section(FeatureEncoding), FeatureEncoding())
    data_processor: Optional[Opaque] = _key(
        "DATA_PROCESSOR", _opaque, None, "processor list; sample_points NUM_POINTS.test is read")
    data_augmentor: Optional[Opaque] = _key(
        "DATA_AUGMENTOR", _opaque, None, "training only, kept verbatim")
    data_split: Optional[Opaque] = _key("DATA_SPLIT", _opaque, None, "kept verbatim")
    info_path: Optional[Opaque] = _key("INFO_PATH", _opaque, None, "kept verbatim")
    get_item_list: Optional[Opaque] = _key("GET_ITEM_LIST", _opaque, None, "kept verbatim")

    @property
    def num_points(self) -> int:
        """Points fed to the network (``sample_points`` NUM_POINTS['test'], default 16384)."""
        if self.data_processor is not None:
            for p in self.data_processor.value():
                if isinstance(p, dict) and p.get("NAME") == "sample_points":
                    n = p.get("NUM_POINTS", {})
                    if isinstance(n, dict) and "test" in n:
                        return int(n["test"])
                    if isinstance(n, int):
                        return n
        return 16384

    @property
    def num_point_features(self) -> int:
        return len(self.point_feature_encoding.used_feature_list)


# --------------------------------------------------------------------------------------------------
# resolved views used by the model and the runtime


@dataclass(frozen=True)
class Sampler:
    """One sampler of an SA layer: pick `count` points from the layer input rows [start, stop)."""

    method: str
    start: int
    stop: int
    count: int


@dataclass(frozen=True)
class Scale:
    """One grouping scale: accept r_in² ≤ d² < r_out², keep the first k hits; MLP widths."""

    r_in: float
    r_out: float
    k: int
    widths: Tuple[int, ...]  # including the input width (3 + C)


@dataclass(frozen=True)
class LayerChannels:
    """Channel widths of one SA layer."""

    in_features: int        # C of the layer input (features without xyz)
    mlp_in: int             # 3 + C
    scale_out: Tuple[int, ...]
    pre_agg: int            # sum of scale_out
    out: int                # after aggregation (= pre_agg if none)
    confidence: Tuple[int, ...]  # confidence MLP widths incl. input and the final 1; () if none


@dataclass(frozen=True)
class GraphNames:
    """The ONNX graphs of one stage (artifact file stems): ``pre`` (first layer's point terms;
    SA layer 0 and the head only), the per-neighbour ``mlp``, the ``post`` graph."""

    pre: Optional[str]
    mlp: str
    post: str


@dataclass(frozen=True)
class LayerPlan:
    """One SA layer: samplers (outputs concatenated in order), grouping scales, whether it emits
    confidence logits (the next S-FPS weights), its graphs."""

    samplers: Tuple[Sampler, ...]
    scales: Tuple[Scale, ...]
    confidence: bool
    graphs: GraphNames


@dataclass(frozen=True)
class VotePlan:
    """Vote candidates = last SA rows [start, stop); offsets clamped to ±max_translation (m)."""

    sample_range: Tuple[int, int]
    max_translation: Tuple[float, float, float]


@dataclass(frozen=True)
class HeadPlan:
    """The head SA: balls (r_in 0) around the vote points over the last SA points, its graphs."""

    scales: Tuple[Scale, ...]
    graphs: GraphNames


@dataclass(frozen=True)
class PostPlan:
    """Official class-agnostic post-processing: sigmoid score >= score_thresh, top
    nms_pre_maxsize, rotated BEV NMS (IoU > nms_thresh suppresses), at most nms_post_maxsize."""

    score_thresh: float
    nms_type: str
    nms_thresh: float
    nms_pre_maxsize: int
    nms_post_maxsize: int
    multi_classes_nms: bool = False


@dataclass(frozen=True)
class Plan:
    """The resolved pipeline of a validated config (:meth:`Det6DConfig.plan`): the one description
    the PyTorch model, ``det6d-export`` (the manifest's ``pipeline``) and the runtime read.

    ``box_coder`` is the yaml section (mean sizes for the torch coder); :attr:`box_code` its
    resolved :class:`~det6d_rt.box_code.BoxCode` (columns, pitch and roll rules).
    """

    num_points: int
    point_cloud_range: Tuple[float, ...]
    feature_channels: int  # point features after x, y, z (1 for KITTI: intensity)
    class_names: Tuple[str, ...]
    weight_gamma: float  # S-FPS weight exponent and F-FPS feature weight (as the model)
    layers: Tuple[LayerPlan, ...]
    vote: VotePlan
    head: HeadPlan
    box_coder: BoxCoderConfig
    post: PostPlan

    @property
    def box_code(self) -> BoxCode:
        return self.box_coder.code

    def to_manifest(self) -> Dict[str, Any]:
        """The manifest's ``pipeline`` field (schema 1, plain JSON types; its field names are those
        of the artifacts already written: ``end`` / ``num`` for a sampler's stop / count,
        ``nsample`` for a scale's k, ``*_deg`` for the coder's angles)."""
        def scale(s: Scale) -> Dict[str, Any]:
            return {"r_in": float(s.r_in), "r_out": float(s.r_out), "nsample": int(s.k)}

        def graphs(g: GraphNames) -> Dict[str, Any]:
            return {"pre": g.pre, "mlp": g.mlp, "post": g.post}

        c = self.box_coder
        return {
            "num_points": self.num_points,
            "point_cloud_range": list(self.point_cloud_range),
            "feature_channels": self.feature_channels,
            "class_names": list(self.class_names),
            "weight_gamma": self.weight_gamma,
            "ffps_gamma": self.weight_gamma,
            "sa_layers": [
                {
                    "samplers": [
                        {"method": s.method, "start": s.start, "end": s.stop, "num": s.count}
                        for s in layer.samplers
                    ],
                    "scales": [scale(s) for s in layer.scales],
                    "confidence": layer.confidence,
                    "graphs": graphs(layer.graphs),
                }
                for layer in self.layers
            ],
            "vote": {
                "sample_range": list(self.vote.sample_range),
                "max_translation": list(self.vote.max_translation),
            },
            "head_sa": {
                "scales": [scale(s) for s in self.head.scales],
                "graphs": graphs(self.head.graphs),
            },
            "box_coder": {
                "name": str(c.name),
                "angle_bin_num": int(c.angle_bin_num),
                "use_mean_size": bool(c.use_mean_size),
                "ground_aware": bool(c.ground_aware),
                "threshold_deg": float(c.threshold),
                "factor_deg": float(c.factor),
                "minus": bool(c.minus),
                # our roll extension, written only when on (manifests of roll-free models as before)
                **({"roll": self.box_code.roll} if self.box_code.roll != "none" else {}),
            },
            "post_processing": dataclasses.asdict(self.post),
        }


@dataclass(frozen=True)
class Det6DConfig:
    """The whole config file."""

    class_names: Tuple[str, ...] = _key(
        "CLASS_NAMES", _list(_str), doc="class names; labels are 1-based")
    data_config: DataConfig = _key("DATA_CONFIG", _section(DataConfig))
    model: ModelConfig = _key("MODEL", _section(ModelConfig))
    optimization: Optional[Opaque] = _key(
        "OPTIMIZATION", _opaque, None, "training only, kept verbatim")

    # -- io -----------------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        """The config as the nested OpenPCDet dict (plain lists / dicts; every field written)."""
        return _dump(self)

    def to_yaml(self) -> str:
        import yaml  # lazy: the runtime parses configs from json manifests without pyyaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def hash(self) -> str:
        """Stable sha256 (hex) of the canonical json form; equal configs give equal hashes."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    # -- derived ------------------------------------------------------------------------------
    @property
    def sa(self) -> SAConfig:
        return self.model.backbone_3d.sa_config

    @property
    def head(self) -> PointHeadConfig:
        return self.model.point_head

    @property
    def coder(self) -> BoxCoderConfig:
        return self.model.point_head.target_config.coder

    @property
    def post(self) -> PostProcessingConfig:
        return self.model.post_processing

    @property
    def num_class(self) -> int:
        return len(self.class_names)

    @property
    def num_layers(self) -> int:
        return len(self.sa.npoint_list)

    @property
    def point_cloud_range(self) -> Tuple[float, ...]:
        return self.data_config.point_cloud_range

    @property
    def num_points(self) -> int:
        return self.data_config.num_points

    def layer_npoint(self, i: int) -> int:
        return int(sum(self.sa.npoint_list[i]))

    def samplers(self, i: int) -> List[Sampler]:
        """Resolved samplers of SA layer `i`, in config order (their outputs are concatenated)."""
        sa = self.sa
        return [
            Sampler(m, int(r[0]), int(r[1]), int(n))
            for m, r, n in zip(sa.sample_method_list[i], sa.sample_range_list[i], sa.npoint_list[i])
        ]

    def scales(self, i: int) -> List[Scale]:
        """Resolved grouping scales of SA layer `i`."""
        sa = self.sa
        c_in = self.channels()[i].mlp_in
        out = []
        prev = 0.0
        for r, k, mlp in zip(sa.radius[i], sa.nsample[i], sa.mlps[i]):
            r_in = prev if sa.dilated_radius_group else 0.0
            out.append(Scale(r_in, float(r), int(k), (c_in,) + tuple(mlp)))
            prev = float(r)
        return out

    def has_confidence(self, i: int) -> bool:
        c = self.sa.confidence_mlps
        return c is not None and i < len(c) and len(c[i]) > 0

    def has_aggregation(self, i: int) -> bool:
        a = self.sa.aggregation_mlps
        return a is not None and i < len(a) and len(a[i]) > 0

    def channels(self) -> List[LayerChannels]:
        """Channel widths of every SA layer."""
        sa = self.sa
        c = self.data_config.num_point_features - 3
        out = []
        for i in range(self.num_layers):
            scale_out = tuple(int(m[-1]) for m in sa.mlps[i])
            pre = sum(scale_out)
            post = int(sa.aggregation_mlps[i][-1]) if self.has_aggregation(i) else pre
            conf = (post,) + tuple(sa.confidence_mlps[i]) + (1,) if self.has_confidence(i) else ()
            out.append(LayerChannels(c, 3 + c, scale_out, pre, post, conf))
            c = post
        return out

    def head_scales(self) -> List[Scale]:
        """Resolved head SA scales (plain balls) with the MLP input width 3 + last SA channels."""
        c_in = 3 + self.channels()[-1].out
        sa = self.head.sa_config
        return [
            Scale(0.0, float(r), int(k), (c_in,) + tuple(m)) for r, k,
            m in zip(sa.radius, sa.nsample, sa.mlps)]

    def head_channels(self) -> Dict[str, Tuple[int, ...]]:
        """Widths (incl. input and output) of the vote, shared FC, cls and reg MLPs."""
        c = self.channels()[-1].out
        sa_out = sum(int(m[-1]) for m in self.head.sa_config.mlps)
        shared = (sa_out,) + tuple(self.head.shared_fc)
        return {
            "vote": (c,) + tuple(self.head.vote_config.vote_fc) + (3,),
            "sa_out": (sa_out,),
            "shared_fc": shared,
            "cls": (shared[-1],) + tuple(self.head.cls_fc) + (self.num_class,),
            "reg": (shared[-1],) + tuple(self.head.reg_fc) + (self.coder.code_size,),
        }

    def plan(self) -> "Plan":
        """The resolved pipeline (:class:`Plan`) the model, ``det6d-export`` and the runtime read."""
        layers = tuple(
            LayerPlan(
                samplers=tuple(self.samplers(i)),
                scales=tuple(self.scales(i)),
                confidence=self.has_confidence(i),
                graphs=GraphNames("sa0_pre" if i == 0 else None, f"sa{i}_mlp", f"sa{i}_post"),
            )
            for i in range(self.num_layers)
        )
        head, post, nms = self.head, self.post, self.post.nms_config
        return Plan(
            num_points=int(self.num_points),
            point_cloud_range=tuple(float(v) for v in self.point_cloud_range),
            feature_channels=int(self.data_config.num_point_features) - 3,
            class_names=tuple(str(c) for c in self.class_names),
            weight_gamma=float(self.sa.weight_gamma),
            layers=layers,
            vote=VotePlan(
                tuple(int(v) for v in head.sample_range),
                tuple(float(v) for v in head.vote_config.max_translation_range),
            ),
            head=HeadPlan(tuple(self.head_scales()), GraphNames("head_pre", "head_mlp", "head_post")),
            box_coder=self.coder,
            post=PostPlan(
                score_thresh=float(post.score_thresh),
                nms_type=str(nms.nms_type),
                nms_thresh=float(nms.nms_thresh),
                nms_pre_maxsize=int(nms.nms_pre_maxsize),
                nms_post_maxsize=int(nms.nms_post_maxsize),
                multi_classes_nms=bool(nms.multi_classes_nms),
            ),
        )

    # -- validation ---------------------------------------------------------------------------
    def validate(self) -> "Det6DConfig":
        """Check it can be built; raise ConfigError naming the first bad key; return self."""
        _validate(self)
        return self


# --------------------------------------------------------------------------------------------------
# validation


def _validate(cfg: Det6DConfig) -> None:
    P = "MODEL"
    if not cfg.class_names:
        raise _err("CLASS_NAMES", "expected at least one class")
    if cfg.model.name not in MODEL_NAMES:
        raise _err(f"{P}.NAME", f"expected one of {MODEL_NAMES}, got {cfg.model.name!r}")

    d = cfg.data_config
    pcr = d.point_cloud_range
    for a in range(3):
        if not pcr[a] < pcr[a + 3]:
            raise _err(
                "DATA_CONFIG.POINT_CLOUD_RANGE", f"min must be < max on axis {a}, got {list(pcr)}")
    used = d.point_feature_encoding.used_feature_list
    if tuple(used[:3]) != ("x", "y", "z"):
        raise _err("DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list",
                   f"must start with x, y, z, got {list(used)}")
    if d.num_points < 1:
        raise _err(
            "DATA_CONFIG.DATA_PROCESSOR",
            f"sample_points NUM_POINTS.test must be >= 1, got {d.num_points}")

    B = f"{P}.BACKBONE_3D"
    if cfg.model.backbone_3d.name != "PointNet2FSMSG":
        raise _err(f"{B}.NAME", f"expected 'PointNet2FSMSG', got {cfg.model.backbone_3d.name!r}")
    S = f"{B}.SA_CONFIG"
    sa = cfg.sa
    if not sa.use_xyz:
        raise _err(f"{S}.USE_XYZ", "must be true (the official layout prepends xyz)")
    if sa.skip_connection:
        raise _err(f"{S}.SKIP_CONNECTION", "skip connections are not supported")
    n_layers = len(sa.npoint_list)
    if n_layers == 0:
        raise _err(f"{S}.NPOINT_LIST", "expected at least one layer")
    for key in ("SAMPLE_RANGE_LIST", "SAMPLE_METHOD_LIST", "RADIUS", "NSAMPLE", "MLPS"):
        v = getattr(sa, key.lower())
        if len(v) != n_layers:
            raise _err(
                f"{S}.{key}", f"expected {n_layers} layers to match NPOINT_LIST, got {len(v)}")
    for key in ("AGGREGATION_MLPS", "CONFIDENCE_MLPS"):
        v = getattr(sa, key.lower())
        if v is not None and len(v) != n_layers:
            raise _err(
                f"{S}.{key}", f"expected {n_layers} layers to match NPOINT_LIST, got {len(v)}")
    if sa.weight_gamma <= 0:
        raise _err(f"{S}.WEIGHT_GAMMA", f"must be > 0, got {sa.weight_gamma}")

    n_in = d.num_points
    for i in range(n_layers):
        nps, rngs, meths = sa.npoint_list[i], sa.sample_range_list[i], sa.sample_method_list[i]
        if len(nps) == 0:
            raise _err(f"{S}.NPOINT_LIST[{i}]", "expected at least one sampler")
        if len(rngs) != len(nps):
            raise _err(f"{S}.SAMPLE_RANGE_LIST[{i}]",
                       f"expected {len(nps)} ranges to match NPOINT_LIST, got {len(rngs)}")
        if len(meths) != len(nps):
            raise _err(f"{S}.SAMPLE_METHOD_LIST[{i}]",
                       f"expected {len(nps)} methods to match NPOINT_LIST, got {len(meths)}")
        for j, (n, (a, b), m) in enumerate(zip(nps, rngs, meths)):
            if m not in SAMPLE_METHODS:
                raise _err(
                    f"{S}.SAMPLE_METHOD_LIST[{i}][{j}]",
                    f"expected one of {SAMPLE_METHODS}, got {m!r}")
            if not (0 <= a < b <= n_in):
                raise _err(f"{S}.SAMPLE_RANGE_LIST[{i}][{j}]",
                           f"expected 0 <= start < stop <= {n_in} (points entering layer {i}), "
                    f"got [{a}, {b}]")
            if not (1 <= n <= b - a):
                raise _err(
                    f"{S}.NPOINT_LIST[{i}][{j}]",
                    f"expected 1..{b - a} (size of the range), got {n}")
            if m == "s-fps" and not (i > 0 and cfg.has_confidence(i - 1)):
                raise _err(f"{S}.SAMPLE_METHOD_LIST[{i}][{j}]",
                           f"s-fps needs confidence logits from layer {i - 1}; "
                           f"CONFIDENCE_MLPS[{i - 1}] is empty" if i > 0 else
                           "s-fps cannot be used in the first layer (no confidence logits)")
            if m == "f-fps" and i == 0 and d.num_point_features <= 3:
                raise _err(f"{S}.SAMPLE_METHOD_LIST[{i}][{j}]", "f-fps needs point features")
        radii, ks, mlps = sa.radius[i], sa.nsample[i], sa.mlps[i]
        if len(radii) == 0:
            raise _err(f"{S}.RADIUS[{i}]", "expected at least one scale")
        if len(ks) != len(radii):
            raise _err(
                f"{S}.NSAMPLE[{i}]", f"expected {len(radii)} scales to match RADIUS, got {len(ks)}")
        if len(mlps) != len(radii):
            raise _err(
                f"{S}.MLPS[{i}]", f"expected {len(radii)} scales to match RADIUS, got {len(mlps)}")
        prev = 0.0
        for s, r in enumerate(radii):
            if r <= 0 or (sa.dilated_radius_group and r <= prev):
                what = ("increasing (DILATED_RADIUS_GROUP)" if sa.dilated_radius_group
                        else "positive")
                raise _err(f"{S}.RADIUS[{i}][{s}]", f"radii must be {what}, got {list(radii)}")
            prev = r
        for s, k in enumerate(ks):
            if k < 1:
                raise _err(f"{S}.NSAMPLE[{i}][{s}]", f"must be >= 1, got {k}")
        for s, m in enumerate(mlps):
            _check_widths(m, f"{S}.MLPS[{i}][{s}]")
        if sa.aggregation_mlps is not None:
            _check_widths(sa.aggregation_mlps[i], f"{S}.AGGREGATION_MLPS[{i}]", allow_empty=True)
        if sa.confidence_mlps is not None:
            _check_widths(sa.confidence_mlps[i], f"{S}.CONFIDENCE_MLPS[{i}]", allow_empty=True)
        n_in = int(sum(nps))

    H = f"{P}.POINT_HEAD"
    h = cfg.head
    expected_head = "PointHeadBox6DVote" if cfg.model.name == "Det6D" else "PointHeadVote"
    if h.name != expected_head:
        raise _err(
            f"{H}.NAME",
            f"expected {expected_head!r} for MODEL.NAME {cfg.model.name!r}, got {h.name!r}")
    if not h.use_bn:
        raise _err(f"{H}.USE_BN", "must be true (official layout)")
    a, b = h.sample_range
    if not (0 <= a < b <= n_in):
        raise _err(
            f"{H}.SAMPLE_RANGE",
            f"expected 0 <= start < stop <= {n_in} (last SA points), got [{a}, {b}]")
    _check_widths(h.vote_config.vote_fc, f"{H}.VOTE_CONFIG.VOTE_FC", allow_empty=True)
    if any(t < 0 for t in h.vote_config.max_translation_range):
        raise _err(
            f"{H}.VOTE_CONFIG.MAX_TRANSLATION_RANGE",
            f"must be >= 0, got {list(h.vote_config.max_translation_range)}")
    hs = h.sa_config
    if len(hs.radius) == 0:
        raise _err(f"{H}.SA_CONFIG.RADIUS", "expected at least one scale")
    if len(hs.nsample) != len(hs.radius):
        raise _err(
            f"{H}.SA_CONFIG.NSAMPLE",
            f"expected {len(hs.radius)} scales to match RADIUS, got {len(hs.nsample)}")
    if len(hs.mlps) != len(hs.radius):
        raise _err(
            f"{H}.SA_CONFIG.MLPS",
            f"expected {len(hs.radius)} scales to match RADIUS, got {len(hs.mlps)}")
    for s, r in enumerate(hs.radius):
        if r <= 0:
            raise _err(f"{H}.SA_CONFIG.RADIUS[{s}]", f"must be > 0, got {r}")
    for s, k in enumerate(hs.nsample):
        if k < 1:
            raise _err(f"{H}.SA_CONFIG.NSAMPLE[{s}]", f"must be >= 1, got {k}")
    for s, m in enumerate(hs.mlps):
        _check_widths(m, f"{H}.SA_CONFIG.MLPS[{s}]")
    _check_widths(h.shared_fc, f"{H}.SHARED_FC")
    _check_widths(h.cls_fc, f"{H}.CLS_FC", allow_empty=True)
    _check_widths(h.reg_fc, f"{H}.REG_FC", allow_empty=True)

    T = f"{H}.TARGET_CONFIG"
    tc = h.target_config
    expected_coder = ("PointBinResidual6DCoder" if cfg.model.name == "Det6D"
                      else "PointBinResidualCoder")
    if tc.box_coder != expected_coder:
        raise _err(
            f"{T}.BOX_CODER",
            f"expected {expected_coder!r} for MODEL.NAME {cfg.model.name!r}, got {tc.box_coder!r}")
    c = tc.coder
    if c.angle_bin_num < 1:
        raise _err(f"{T}.BOX_CODER_CONFIG.angle_bin_num", f"must be >= 1, got {c.angle_bin_num}")
    if c.pred_velo:
        raise _err(f"{T}.BOX_CODER_CONFIG.pred_velo", "velocity outputs are not supported")
    if c.roll not in ROLL_MODES:
        raise _err(f"{T}.BOX_CODER_CONFIG.roll", f"expected one of {ROLL_MODES}, got {c.roll!r}")
    if c.roll != "none" and not c.is_6d:
        raise _err(f"{T}.BOX_CODER_CONFIG.roll",
                   f"a roll column needs the PointBinResidual6DCoder, got {c.name!r}")
    if c.use_mean_size:
        if c.mean_size is None or len(c.mean_size) != cfg.num_class:
            got = "none" if c.mean_size is None else len(c.mean_size)
            raise _err(f"{T}.BOX_CODER_CONFIG.mean_size",
                       f"use_mean_size needs {cfg.num_class} (dx, dy, dz) rows (one per class), "
                f"got {got}")
        if any(v <= 0 for row in c.mean_size for v in row):
            raise _err(f"{T}.BOX_CODER_CONFIG.mean_size", "sizes must be > 0")

    Q = f"{P}.POST_PROCESSING"
    pp = cfg.post
    if not 0.0 <= pp.score_thresh <= 1.0:
        raise _err(f"{Q}.SCORE_THRESH", f"expected a value in [0, 1], got {pp.score_thresh}")
    if pp.output_raw_score:
        raise _err(f"{Q}.OUTPUT_RAW_SCORE", "must be false")
    n = pp.nms_config
    if n.multi_classes_nms:
        raise _err(f"{Q}.NMS_CONFIG.MULTI_CLASSES_NMS", "must be false (class-agnostic NMS only)")
    if n.nms_type not in NMS_TYPES:
        raise _err(f"{Q}.NMS_CONFIG.NMS_TYPE", f"expected one of {NMS_TYPES}, got {n.nms_type!r}")
    if not 0.0 <= n.nms_thresh <= 1.0:
        raise _err(f"{Q}.NMS_CONFIG.NMS_THRESH", f"expected a value in [0, 1], got {n.nms_thresh}")
    if n.nms_pre_maxsize < 1:
        raise _err(f"{Q}.NMS_CONFIG.NMS_PRE_MAXSIZE", f"must be >= 1, got {n.nms_pre_maxsize}")
    if n.nms_post_maxsize < 1:
        raise _err(f"{Q}.NMS_CONFIG.NMS_POST_MAXSIZE", f"must be >= 1, got {n.nms_post_maxsize}")


def _check_widths(widths, path: str, allow_empty: bool = False) -> None:
    if not widths and not allow_empty:
        raise _err(path, "expected at least one width")
    for j, w in enumerate(widths):
        if w < 1:
            raise _err(f"{path}[{j}]", f"widths must be >= 1, got {w}")


# --------------------------------------------------------------------------------------------------
# entry points


def from_dict(d: Dict[str, Any], *, validate: bool = True) -> Det6DConfig:
    """Parse the nested OpenPCDet dict; an unknown key or bad type is a ConfigError naming it."""
    cfg = _parse(Det6DConfig, d, "")
    return cfg.validate() if validate else cfg


def from_yaml(source: Union[str, os.PathLike], *, validate: bool = True) -> Det6DConfig:
    """Parse a yaml file (path) or yaml text. Errors from a file name the file."""
    import yaml  # lazy: only yaml parsing needs pyyaml

    text: str
    where = None
    if isinstance(source, os.PathLike) or (
        "\n" not in str(source) and (
            Path(str(source)).suffix in (".yaml", ".yml") or os.path.isfile(str(source)))
    ):
        where = os.fspath(source)
        try:
            text = Path(where).read_text()
        except OSError as e:
            raise ConfigError(f"{where}: cannot read config ({e.strerror or e})") from None
    else:
        text = str(source)
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{where or '<yaml text>'}: not valid yaml ({e})") from None
    try:
        return from_dict(d if d is not None else {}, validate=validate)
    except ConfigError as e:
        if where:
            raise ConfigError(f"{where}: {e}") from None
        raise


def config_path(name: str = "det6d_car") -> Path:
    """Path of a shipped config (``det6d_car``, ``3dssd_sasa_car``, ``3dssd_car``)."""
    if name not in CONFIG_NAMES:
        raise ConfigError(f"config name: expected one of {CONFIG_NAMES}, got {name!r}")
    return CONFIG_DIR / f"{name}.yaml"


def default_config(name: str = "det6d_car") -> Det6DConfig:
    """A shipped config, parsed and validated."""
    return from_yaml(config_path(name))


def default_for_weights(state: Mapping[str, Any]) -> str:
    """The shipped config a checkpoint without an embedded config is read with, chosen by its
    weights (anything with a ``.shape``: torch tensors or numpy arrays): 30 regression outputs with
    confidence MLPs ⇒ ``3dssd_sasa_car``, 30 without ⇒ ``3dssd_car``, else ``det6d_car``. The one
    rule of ``det6d-export`` and ``det6d_rt.model.load_model``; the chosen config is then checked
    against every shape."""
    regs = sorted((k for k in state
                   if k.startswith("point_head.reg_layers.") and k.endswith(".weight")),
                  key=lambda k: int(k.split(".")[2]))
    if regs and int(state[regs[-1]].shape[0]) == 30:
        has_conf = any(".confidence_mlp." in k for k in state)
        return "3dssd_sasa_car" if has_conf else "3dssd_car"
    return "det6d_car"


def _vocabulary() -> Dict[str, str]:
    """yaml path → 'default: meaning' for every key we read (generated from the dataclasses)."""
    out: Dict[str, str] = {}

    def walk(cls, prefix):
        for f in dataclasses.fields(cls):
            if "key" not in f.metadata:
                continue
            path = _join(prefix, f.metadata["key"])
            conv = f.metadata["conv"]
            sub = getattr(conv, "section", None)
            if sub is None and conv is _coder_cfg:
                sub = BoxCoderConfig
            if sub is not None:
                walk(sub, path)
                continue
            if f.default is dataclasses.MISSING:
                default = "required"
            else:
                default = f"default {_dump_value(f.default)!r}"
            out[path] = f"{default}: {f.metadata['doc']}".rstrip(": ")

    walk(Det6DConfig, "")
    return out


VOCABULARY: Dict[str, str] = _vocabulary()
