"""What every bench script ends with: its JSON record written to ``--out`` (folders made) and said."""

from __future__ import annotations

import json
from pathlib import Path


def write_record(out: str | Path, record: dict) -> Path:
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {p}")
    return p
