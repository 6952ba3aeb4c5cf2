"""Thread-safe warning filters for scikit-learn's parallel loops.

scikit-learn runs each task of its ``Parallel`` (every tree a forest fits or predicts)
inside ``sklearn.utils.parallel._FuncWrapper``, which enters ``warnings.catch_warnings()``,
empties the filters (``warnings.resetwarnings``) and adds back those captured when the loop
started. ``catch_warnings`` swaps the module-global ``warnings.filters`` and is not
thread-safe before Python's context-aware warnings: when two threads (a forest with
``n_jobs`` > 1, or two forests predicting on two threads) interleave those steps, one of them
restores a list another had emptied or was still refilling. ``warnings.filters`` can then
end up empty; every later loop captures the empty list, and every task warns that
"``sklearn.utils.parallel.delayed`` should be used with ``sklearn.utils.parallel.Parallel``"
(thousands of lines from one stage, at random, because a thread switch has to land inside
those few statements). A lock around the wrapper's set-up is not enough: the tasks
themselves enter ``catch_warnings`` (``check_array`` does, to turn ``ComplexWarning`` into
an error) and interleave with another thread's reset.

A task that runs in this process shares the caller's filters anyway (they are global), so
re-installing them does nothing but open that race. :func:`guard_warning_filters` replaces
``_FuncWrapper.__call__`` *in this process* by one that applies only scikit-learn's
configuration; a process-based backend unpickles the class in the worker, where the original
call still installs the captured filters. Without the reset no filter is ever removed: the
worst an interleaving of the tasks' own ``catch_warnings`` can do is leave one of their
filters behind (``('error', ComplexWarning)``; ``warnings`` keeps no duplicates).
"""

from __future__ import annotations

import functools
import sys
from typing import Any

from sklearn import config_context
from sklearn.utils import parallel as sklearn_parallel


def guard_warning_filters() -> bool:
    """Replace ``_FuncWrapper.__call__`` once per process (module docstring); ``False`` when
    there is nothing to guard: warnings are context-aware (``sys.flags``), or this
    scikit-learn has no ``_FuncWrapper``."""
    wrapper = getattr(sklearn_parallel, "_FuncWrapper", None)
    if getattr(sys.flags, "context_aware_warnings", False) or wrapper is None:
        return False
    call = wrapper.__call__
    if getattr(call, "_guarded", False):
        return True

    @functools.wraps(call)
    def in_process(self: Any, *args: Any, **kwargs: Any) -> Any:
        with config_context(**getattr(self, "config", {})):
            return self.function(*args, **kwargs)

    in_process._guarded = True  # type: ignore[attr-defined]
    wrapper.__call__ = in_process
    return True
