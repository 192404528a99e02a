"""Run libsumo code in a fresh process.

libsumo holds one simulation per process, and a second ``libsumo.start`` silently replaces the
running one, so no test may open a :class:`~drarl_sumo.sim.session.SumoSim` in the pytest
process itself. :func:`run_isolated` runs a top-level (importable) function in a new ``spawn``
process and hands back its result.

The child imports the function's module by name: pytest puts ``tests/`` on ``sys.path`` and a
spawned child inherits ``sys.path``, so functions defined at module level of a test file work.
Assertion rewriting is not active in the child: let the function *measure* and return plain data
(dicts, lists, floats), and assert in the test.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")

#: Generous bound on one isolated run [s]; a hang fails the test instead of blocking the suite.
TIMEOUT_S = 120.0


def run_isolated(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Call ``fn(*args, **kwargs)`` in a fresh ``spawn`` process and return its result.

    Args:
        fn: a module-level function (pickled by reference, imported again in the child).
        *args, **kwargs: picklable arguments.

    Returns:
        ``fn``'s (picklable) return value.

    Raises:
        Exception: whatever ``fn`` raised in the child (with the child's traceback attached as
            the cause); ``concurrent.futures.process.BrokenProcessPool`` when the child died;
            ``TimeoutError`` after :data:`TIMEOUT_S`.
    """
    return run_isolated_within(TIMEOUT_S, fn, *args, **kwargs)


def run_isolated_within(timeout_s: float, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """:func:`run_isolated` with its own bound [s] (a child that trains, on a busy machine)."""
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx)
    try:
        return pool.submit(fn, *args, **kwargs).result(timeout=timeout_s)
    except TimeoutError:
        # a hung SUMO would block shutdown(wait=True): end our own worker first
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.kill()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
