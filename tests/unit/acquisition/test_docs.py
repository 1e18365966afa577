"""docs/capture-format.md stays true: its examples parse and have no problems."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema

from acquisition.manifest import (
    capture_schema,
    manifest_problems,
    parse_manifest,
    parse_rig_calibration,
)

DOC = Path(__file__).resolve().parents[3] / "docs" / "capture-format.md"


def _blocks() -> list[object]:
    return [json.loads(b) for b in re.findall(r"```json\n(.*?)\n```", DOC.read_text(), re.S)]


def test_examples_in_the_docs_are_valid() -> None:
    problems_block, full, rig_doc, ref = _blocks()
    assert isinstance(problems_block, list) and {"file", "field", "reason"} <= set(problems_block[0])
    manifest, problems = parse_manifest(json.dumps(full))
    assert problems == [] and manifest is not None
    assert manifest_problems(manifest) == []
    jsonschema.validate(full, capture_schema())
    rig, problems = parse_rig_calibration(json.dumps(rig_doc))
    assert problems == [] and rig is not None
    ref_manifest, problems = parse_manifest(json.dumps(ref))
    assert problems == [] and ref_manifest is not None
    assert ref_manifest.rig.calibration is not None
    assert manifest_problems(ref_manifest, rig) == []
