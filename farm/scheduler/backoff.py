"""How long a failed job waits before its next attempt.

Exponential back-off with "equal jitter": attempt ``n``'s delay is drawn from
``[d/2, d]`` with ``d = min(max, base * 2**(n-1))``. Exponential, so a fault that fails
every job in seconds (a full disk, a store that refuses writes, a broken node) spreads
the retries out over minutes instead of spending each job's attempts at once; jittered,
so the jobs of a farm-wide fault do not all come back in the same second.
"""

from __future__ import annotations

import random

from farm.settings import FarmSettings


def retry_backoff_s(
    settings: FarmSettings, attempt: int, rng: random.Random | None = None
) -> float:
    """Seconds to wait after failed attempt number ``attempt`` (1 for the first)."""
    base = settings.retry_backoff_s
    if base <= 0:
        return 0.0
    delay = min(settings.retry_backoff_max_s, base * 2.0 ** max(attempt - 1, 0))
    return delay / 2.0 + (rng or random).uniform(0.0, delay / 2.0)
