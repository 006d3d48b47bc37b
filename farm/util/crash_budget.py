"""How often a process the farm depends on may die on its own before it gives up.

Celery's main process under ``farm worker`` and the embedded Redis under ``farm run``
are restarted when they die (a crash, an OOM kill of it alone), after a back-off that
doubles with each death, as a service manager would; the farm gives up (exits
non-zero, for the service manager or the user to act on) only when deaths come too
fast: more than ``max_deaths`` within ``window_s``. A policy of plain numbers, so that
it is tested without processes.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable


class CrashBudget:
    def __init__(
        self,
        max_deaths: int = 5,
        window_s: float = 600.0,
        first_delay_s: float = 1.0,
        max_delay_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.max_deaths, self.window_s = max_deaths, window_s
        self.first_delay_s, self.max_delay_s = first_delay_s, max_delay_s
        self.clock = clock
        self.deaths: deque[float] = deque()
        self.total = 0

    def death(self) -> float | None:
        """Count a death now; the seconds to wait before the restart, or None when the
        budget is spent (too many deaths within the window)."""
        now = self.clock()
        self.total += 1
        self.deaths.append(now)
        while self.deaths and now - self.deaths[0] > self.window_s:
            self.deaths.popleft()
        if len(self.deaths) > self.max_deaths:
            return None
        return min(self.first_delay_s * 2 ** (len(self.deaths) - 1), self.max_delay_s)
