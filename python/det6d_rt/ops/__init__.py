"""Point and box ops of det6d_rt: numpy in, numpy out, backed by the compiled C++ core.

Every op validates its arguments once here (see ``_validate``) and calls the private ``_ext`` module,
which releases the GIL while it runs. Ops hold no global state except the thread budget below, and
may be called from several threads at once. Semantics (tie rules, radius boundaries, padding) are
documented per op and pinned by the plain-numpy implementations in :mod:`det6d_rt.reference`.
"""

from __future__ import annotations

from types import FunctionType as _FunctionType

from .. import _ext
from ._validate import check_int as _check_int
from .sampling import (  # noqa: F401
    crop_rows,
    feature_furthest_point_sample,
    furthest_point_sample,
    weighted_furthest_point_sample,
)
from .neighbors import (  # noqa: F401
    ball_query,
    ball_query_multi,
    group_points,
    group_points_ragged,
    group_ragged_hoisted,
    segment_max,
)
from .mlp import (  # noqa: F401
    center_terms,
    mlp_bf16_path,
    mlp_int8_path,
    mlp_max_has_fast_path,
    mlp_max_hoisted,
    pack_mlp,
    pack_mlp_bf16,
    pack_mlp_int8,
)
from .geometry import (  # noqa: F401  (box ops, issue 3)
    boxes_to_corners,
    decode_boxes,
    iou_3d,
    iou_3d_aligned,
    iou_bev,
    iou_bev_aligned,
    matrix_to_euler,
    nms,
    rotation_matrices,
)


def set_num_threads(n: int) -> None:
    """Set how many threads the C++ ops may use (default 1; the Detector sets it from its budget).

    ``1 <= n <= 2**31 - 1`` (a C int). An op starts at most ``n`` threads per call, and never more
    than it has chunks of work; more than the hardware's threads only adds start-up cost.
    """
    _ext.set_num_threads(_check_int(n, "n", low=1, high=2**31 - 1))


def get_num_threads() -> int:
    """Threads the C++ ops may use."""
    return int(_ext.get_num_threads())


def pool_hold(hold: bool) -> None:
    """``True``: keep the C++ ops' idle pool workers polling between calls (not sleeping after
    their ~100 us poll) until the matching ``False``; holds nest, and a release without a hold does
    nothing. For many parallel calls separated by short serial work, such as a
    :class:`det6d_rt.Detector` frame (``Detector(hold_pool=True)`` holds it per frame): no call then
    waits for a worker to wake. The polling worker keeps a core busy: on cores shared with other
    processes it loses its time slices and the calls wait longer than for a sleeping worker, so
    hold only on cores of your own, and release before other threads need them.
    ``DET6D_SPIN_US=0`` turns polling off, held or not.
    """
    if not isinstance(hold, bool):
        raise TypeError(f"hold: expected a bool, got {type(hold).__name__}")
    _ext.pool_hold(hold)


def pool_holds() -> int:
    """Holds taken by :func:`pool_hold` and not released yet (0 when the pool may sleep)."""
    return int(_ext.pool_holds())


# Public functions only: importing a submodule also binds its name (sampling, neighbors, ...) in
# this package, and `annotations` comes from the __future__ import; neither belongs here.
__all__ = sorted(
    k for k, v in globals().items() if not k.startswith("_") and isinstance(v, _FunctionType)
)
