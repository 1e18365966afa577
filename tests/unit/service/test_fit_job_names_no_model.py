"""The job layer names no fit model: what a model consumes and needs comes from
``fitting.registry``, so adding a model touches the model and its test entry only."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
#: the names the fit job used to branch on (18 hits before the registry)
MODEL_NAMES = re.compile(r'"ssf"|halfdiff|ssf-complete|"microfacet"')


def test_no_job_module_names_a_model() -> None:
    hits = [f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
            for path in sorted((ROOT / "service" / "jobs").glob("*.py"))
            for n, line in enumerate(path.read_text().splitlines(), 1)
            if MODEL_NAMES.search(line)]
    assert hits == []
