"""Regenerate docs/openapi.json and the endpoint table of docs/api.md from the code."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.app import openapi_schema  # noqa: E402


def endpoint_table(spec: dict) -> str:  # type: ignore[type-arg]
    rows = ["| endpoint | scope | what it does |", "|---|---|---|"]
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            rows.append(f"| `{method.upper()} {path}` | {op['x-matacq-scope']} | {op.get('summary', '')} |")
    return "\n".join(rows)


def main() -> None:
    spec = openapi_schema()
    (ROOT / "docs" / "openapi.json").write_text(json.dumps(spec, indent=2) + "\n")
    api = ROOT / "docs" / "api.md"
    text = api.read_text()
    text = re.sub(r"(<!-- endpoints:start -->\n).*?(<!-- endpoints:end -->)",
                  lambda m: m.group(1) + endpoint_table(spec) + "\n" + m.group(2), text, flags=re.S)
    api.write_text(text)


if __name__ == "__main__":
    main()
