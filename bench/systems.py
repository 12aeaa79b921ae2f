"""Systems of any size for benchmarks and tests: lee2014's vehicles around the payload's top edge."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np

from protocol.system import System, system_from_dict


def ring_system(n: int) -> System:
    """lee2014 with ``n`` vehicles attached on an ellipse around the top of the payload box."""
    doc = tomllib.loads((resources.files("protocol.systems") / "lee2014.toml").read_text())
    angles = 2 * np.pi * np.arange(n) / n
    doc["name"] = f"ring{n}"
    doc["vehicle"] = [
        {"id": i + 1, "attach_m": [0.5 * np.cos(a), 0.4 * np.sin(a), -0.1]} for i, a in enumerate(angles)
    ]
    return system_from_dict(doc, f"ring_system({n})")
