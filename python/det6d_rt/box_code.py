"""The resolved box code: column layout and decode rule of the point-wise box code (DESIGN.md §5).

A leaf module (it imports neither :mod:`det6d_rt.config` nor :mod:`det6d_rt.ops`): every coder reads
its layout from :class:`BoxCode` — the numpy coder (:mod:`det6d_rt.box_coder`), the torch coder
(:mod:`det6d_rt.model.box_coder`) and the C++ decoder (:func:`det6d_rt.ops.decode_boxes`, through
:meth:`BoxCode.cpp_args`). The layout and the decode formulas are in :mod:`det6d_rt.box_coder`.

:meth:`BoxCode.from_keys` is the one place where OpenPCDet's coder keys (coder name,
``ground_aware``, ``minus``, ``threshold``, ``factor``, our ``roll``) map to a pitch and a roll rule;
:class:`det6d_rt.config.BoxCoderConfig` and :meth:`BoxCode.from_openpcdet` (a raw
``BOX_CODER_CONFIG`` dict) both go through it.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Dict, Mapping, Tuple

import numpy as np

__all__ = ["MIN_DIM", "PITCH_MODES", "ROLL_MODES", "CODER_NAMES", "BoxCode"]

MIN_DIM = 1e-5  # metres: the official clamp before log(dims) in the encoders

PITCH_MODES = ("ground_aware", "ground_aware_minus", "direct", "none")
ROLL_MODES = ("none", "direct")
CODER_NAMES = ("PointBinResidual6DCoder", "PointBinResidualCoder")
_CODER_6D = CODER_NAMES[0]

# The C++ decoder's mode numbers (det6d::BoxCode in cpp/): the one table.
_CPP_PITCH = {"ground_aware": 0, "ground_aware_minus": 1, "direct": 2, "none": 3}
_CPP_ROLL = {"none": 0, "direct": 1}
_PITCH_COLUMNS = {"ground_aware": 2, "ground_aware_minus": 2, "direct": 1, "none": 0}
_ROLL_COLUMNS = {"none": 0, "direct": 1}


@dataclass(frozen=True)
class BoxCode:
    """A resolved box code: ``angle_bin_num`` yaw bins, the ``pitch`` rule (:data:`PITCH_MODES`),
    the ``roll`` rule (:data:`ROLL_MODES`), the slope threshold and pitch factor in degrees.

    A model config states the code in OpenPCDet's yaml vocabulary
    (:class:`det6d_rt.config.BoxCoderConfig`); :meth:`from_keys` resolves those keys.
    """

    angle_bin_num: int = 12
    pitch: str = "ground_aware"
    roll: str = "none"
    threshold_deg: float = 10.0
    factor_deg: float = 45.0

    def __post_init__(self):
        nb = self.angle_bin_num
        if isinstance(nb, bool) or not isinstance(nb, numbers.Integral):
            raise TypeError(f"angle_bin_num: expected an integer, got {self.angle_bin_num!r}")
        if self.angle_bin_num < 1:
            raise ValueError(f"angle_bin_num: expected an integer >= 1, got {self.angle_bin_num}")
        if self.pitch not in PITCH_MODES:
            raise ValueError(f"pitch: expected one of {PITCH_MODES}, got {self.pitch!r}")
        if self.roll not in ROLL_MODES:
            raise ValueError(f"roll: expected one of {ROLL_MODES}, got {self.roll!r}")
        for name in ("threshold_deg", "factor_deg"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v}")

    # -- from OpenPCDet keys ------------------------------------------------------------------
    @classmethod
    def from_keys(
        cls,
        name: str = _CODER_6D,
        *,
        angle_bin_num: int = 12,
        ground_aware: bool = True,
        minus: bool = False,
        threshold: float = 10.0,
        factor: float = 45.0,
        roll: str = "none",
    ) -> "BoxCode":
        """The code OpenPCDet's coder keys select (their official defaults as defaults).

        ``PointBinResidualCoder`` (3DSSD / SASA): no pitch, no roll columns (its ``roll`` key is
        not read: :mod:`det6d_rt.config` refuses a roll with that coder). ``PointBinResidual6DCoder``
        (Det6D): ``ground_aware`` → a slope gate and residual (``minus``: the |ry| > threshold
        variant), else one directly regressed ry; ``roll`` "direct" adds one regressed roll column
        (our extension).
        """
        if name not in CODER_NAMES:
            raise ValueError(f"name: expected one of {CODER_NAMES}, got {name!r}")
        if name != _CODER_6D:
            pitch, roll = "none", "none"
        elif ground_aware:
            pitch = "ground_aware_minus" if minus else "ground_aware"
        else:
            pitch = "direct"
        return cls(angle_bin_num=angle_bin_num, pitch=pitch, roll=roll,
                   threshold_deg=threshold, factor_deg=factor)

    @classmethod
    def from_openpcdet(cls, box_coder_config: Mapping) -> "BoxCode":
        """From an OpenPCDet ``BOX_CODER_CONFIG`` dict (keys case-insensitive).

        Keys (official defaults): ``angle_bin_num`` (12), ``ground_aware`` (True), ``minus``
        (False), ``threshold`` (10, degrees), ``factor`` (45, degrees), ``use_mean_size`` (must be
        given and False: a missing key is refused; ``mean_size`` is then ignored),
        ``pred_velo`` (must be False), ``name`` (the ``BOX_CODER``, default
        ``PointBinResidual6DCoder``), our ``roll`` ("none" | "direct"). Unknown keys raise
        ValueError. The keys map to a code through :meth:`from_keys`.
        """
        c = {str(k).lower(): v for k, v in dict(box_coder_config).items()}
        known = {
            "angle_bin_num", "ground_aware", "minus", "threshold", "factor", "use_mean_size",
            "mean_size", "pred_velo", "name", "roll",
        }
        unknown = sorted(set(c) - known)
        if unknown:
            raise ValueError(
                f"box_coder_config: expected keys from {sorted(known)}, got unknown keys {unknown}"
            )
        if c.get("use_mean_size", True):
            raise ValueError(
                "box_coder_config: use_mean_size: expected False (Det6D uses False), got "
                f"{c.get('use_mean_size', 'no key')}"
            )
        if c.get("pred_velo", False):
            raise ValueError("box_coder_config: pred_velo: expected False, got True")
        name = str(c.get("name", _CODER_6D))
        if name not in CODER_NAMES:
            raise ValueError(
                "box_coder_config: name: expected 'PointBinResidual6DCoder' or "
                f"'PointBinResidualCoder', got {name!r}"
            )
        roll = str(c.get("roll", "none"))
        if roll != "none" and name != _CODER_6D:
            raise ValueError(f"box_coder_config: roll: a roll column needs the {_CODER_6D}, got "
                             f"roll {roll!r} with {name!r}")
        return cls.from_keys(
            name,
            angle_bin_num=int(c.get("angle_bin_num", 12)),
            ground_aware=bool(c.get("ground_aware", True)),
            minus=bool(c.get("minus", False)),
            threshold=float(c.get("threshold", 10.0)),
            factor=float(c.get("factor", 45.0)),
            roll=roll,
        )

    # -- layout -------------------------------------------------------------------------------
    @property
    def pitch_columns(self) -> int:
        return _PITCH_COLUMNS[self.pitch]

    @property
    def roll_columns(self) -> int:
        return _ROLL_COLUMNS[self.roll]

    @property
    def has_pitch_gate(self) -> bool:
        """Pitch block = [gate logit, residual] (ground_aware, ground_aware_minus)."""
        return self.pitch in ("ground_aware", "ground_aware_minus")

    @property
    def pitch_start(self) -> int:
        """First column of the pitch block (30 for the official code)."""
        return 6 + 2 * self.angle_bin_num

    @property
    def roll_start(self) -> int:
        return self.pitch_start + self.pitch_columns

    @property
    def code_size(self) -> int:
        return self.roll_start + self.roll_columns

    @property
    def bin_size(self) -> float:
        """Yaw bin width δ = 2π / B, radians."""
        return 2.0 * np.pi / self.angle_bin_num

    def layout(self) -> Dict[str, Tuple[int, int]]:
        """Column slices of the code: name → (start, stop)."""
        b, p0, r0 = self.angle_bin_num, self.pitch_start, self.roll_start
        out = {
            "center": (0, 3), "log_size": (3, 6), "bin_logits": (6, 6 + b),
            "bin_residuals": (6 + b, 6 + 2 * b),
        }
        if self.has_pitch_gate:
            out["pitch_logit"] = (p0, p0 + 1)
            out["pitch_residual"] = (p0 + 1, p0 + 2)
        elif self.pitch == "direct":
            out["pitch"] = (p0, p0 + 1)
        if self.roll == "direct":
            out["roll"] = (r0, r0 + 1)
        return out

    @property
    def threshold_rad(self) -> float:
        return float(np.deg2rad(self.threshold_deg))

    @property
    def factor_rad(self) -> float:
        return float(np.deg2rad(self.factor_deg))

    def cpp_args(self) -> Tuple[int, int, int, float, float]:
        """(bins, pitch mode, roll mode, threshold rad, factor rad): the C++ decoder's arguments."""
        return (int(self.angle_bin_num), _CPP_PITCH[self.pitch], _CPP_ROLL[self.roll],
                self.threshold_rad, self.factor_rad)
