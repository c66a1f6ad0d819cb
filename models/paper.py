"""The paper's published tables (Estiri & Mirinejad, Tables II-IV), shipped with the package.

Reports print our measured figures beside these; nothing here is ever used as a result.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any


@cache
def paper_tables() -> dict[str, Any]:
    """The contents of ``tables.json`` from the paper's shared folder (a copy ships in models/data)."""
    text = resources.files("models").joinpath("data/paper_tables.json").read_text(encoding="utf-8")
    data: dict[str, Any] = json.loads(text)
    return data
