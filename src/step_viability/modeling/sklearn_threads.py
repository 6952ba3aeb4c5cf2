"""Thread-safe warning filters for scikit-learn's parallel loops.

scikit-learn runs each task of its ``Parallel`` (every tree a forest fits or predicts)
inside ``sklearn.utils.parallel._FuncWrapper``, which enters ``warnings.catch_warnings()``,
empties the filters (``warnings.resetwarnings``) and adds back those captured when the loop
started. ``catch_warnings`` swaps the module-global ``warnings.filters`` and is not
thread-safe before Python's context-aware warnings: when two threads (a forest with
``n_jobs`` > 1, or two forests predicting on two threads) interleave those steps, one of them
restores a list another was still refilling. ``warnings.filters`` can then end up empty;
every later loop captures the empty list, and every task warns that
"``sklearn.utils.parallel.delayed`` should be used with ``sklearn.utils.parallel.Parallel``"
(thousands of lines from one stage, at random, because a thread switch has to land inside
those few statements).

:func:`guard_warning_filters` wraps ``_FuncWrapper.__call__`` so that its set-up and its
restore run under one process-wide lock, released while the task itself runs: the trees
still fit in parallel, and every ``catch_warnings`` enters and leaves with the filters whole.
"""

from __future__ import annotations

import functools
import sys
import threading
from collections.abc import Callable
from typing import Any

from sklearn.utils import parallel as sklearn_parallel

_LOCK = threading.Lock()


def _unlocked(function: Callable[..., Any]) -> Callable[..., Any]:
    """``function`` run with the lock released (the caller holds it)."""

    @functools.wraps(function)
    def run(*args: Any, **kwargs: Any) -> Any:
        _LOCK.release()
        try:
            return function(*args, **kwargs)
        finally:
            _LOCK.acquire()

    return run


def guard_warning_filters() -> bool:
    """Wrap ``_FuncWrapper.__call__`` once per process (module docstring); ``False`` when
    there is nothing to guard: warnings are context-aware (``sys.flags``), or this
    scikit-learn has no ``_FuncWrapper``."""
    wrapper = getattr(sklearn_parallel, "_FuncWrapper", None)
    if getattr(sys.flags, "context_aware_warnings", False) or wrapper is None:
        return False
    call = wrapper.__call__
    if getattr(call, "_guarded", False):
        return True

    @functools.wraps(call)
    def guarded(self: Any, *args: Any, **kwargs: Any) -> Any:
        task = self.function
        self.function = _unlocked(task)
        try:
            with _LOCK:
                return call(self, *args, **kwargs)
        finally:
            self.function = task

    guarded._guarded = True  # type: ignore[attr-defined]
    wrapper.__call__ = guarded
    return True
