"""Shared bits of the benchmark scripts: what machine a result came from, and writing the JSON record."""

from __future__ import annotations

import json
import os
import platform
from datetime import datetime, timezone
from pathlib import Path
from typing import Any


def machine_meta(**extra: Any) -> dict[str, Any]:
    """Date (UTC), CPU model, visible CPUs and library versions, plus ``extra``."""
    import numpy as np
    import scipy

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "cpu": cpu, "cpus_visible": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__, **extra}


def write_results(path: str | Path, meta: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    """Write ``{"meta": …, "rows": …}`` to ``path`` (creating its folder) and print the meta line."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(json.dumps(meta))
