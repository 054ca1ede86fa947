"""``python -m estimators.cli``: the ``hgplvm`` command."""

from __future__ import annotations

from . import main

raise SystemExit(main())
