"""One model number of a run's configuration with its source (``fusion.estimators.setup``; printed in the
run summary and its JSON ``model`` rows)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class ModelNumber:
    name: str
    value: object
    unit: str
    source: str
    sigma: Optional[float] = None

    def text(self) -> str:
        v = self.value
        val = ", ".join(f"{x:.4g}" for x in v) if isinstance(v, (tuple, list)) else (f"{v:.4g}" if isinstance(v, float) else str(v))
        sig = f" +- {self.sigma:.2g}" if self.sigma is not None else ""
        return f"{val}{sig} {self.unit} ({self.source})"
