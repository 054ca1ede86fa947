"""Whole-clip fitting with a learnt dynamics prior (filled in below)."""

from __future__ import annotations

import json
from typing import Any

__all__ = ["dynamics_arg"]


def dynamics_arg(text: str) -> Any:
    """The ``--dynamics`` command-line value: ``root``, names ``a,b`` or a JSON object."""
    text = text.strip()
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"--dynamics is not valid JSON: {e}") from None
    if text in ("root", "true", "1"):
        return True
    return [n.strip() for n in text.split(",") if n.strip()]
