"""The resolved pipeline plan: what det6d-export writes as the manifest's ``pipeline``.

``fixtures/manifest_schema1_pipelines.json`` holds, for the shipped configs and the box-code
variants, the ``config`` and ``pipeline`` fields that the schema-1 exporter wrote before the plan
became one typed definition (captured from that code). Manifests already written must keep loading:
the plan derived from each config must still be that pipeline, field for field.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from det6d_rt import config as C
from det6d_rt.runtime.artifact import plan_from_config

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "manifest_schema1_pipelines.json"
OLD = json.loads(FIXTURE.read_text())


@pytest.mark.parametrize("name", sorted(OLD))
def test_plan_is_the_schema1_pipeline(name):
    old = OLD[name]
    assert plan_from_config(C.from_dict(old["config"])) == old["pipeline"]
