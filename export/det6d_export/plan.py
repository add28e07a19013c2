"""Config (OpenPCDet vocabulary, as a plain dict) → the runtime's pipeline plan (in the manifest).

The plan is explicit — the runtime executes it without re-reading the config: per SA layer the
samplers (method, slice, count), the scales (shell radii, group size), and the graph names; then the
vote / head SA / decode / post-processing parameters. It is derived by
:func:`det6d_rt.runtime.artifact.plan_from_config` from the typed, validated config, the same
function the runtime uses to check a manifest's ``pipeline`` on load (one definition, two users).
"""

from __future__ import annotations

from typing import Any, Dict

from det6d_rt import config as cfgmod
from det6d_rt.runtime.artifact import plan_from_config


def make_plan(cfg: Dict[str, Any]) -> Dict[str, Any]:
    """The plan of `cfg`; a config the model cannot build is a ConfigError naming the key."""
    return plan_from_config(cfgmod.from_dict(cfg))
