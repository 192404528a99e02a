"""When a progress bar is drawn.

A bar is drawn only for a caller that asks for it (``progress=True``, no ``--quiet``) and only
on a terminal: redirected into a log, tqdm's carriage-return frames are noise (a 20-minute run
leaves thousands of them on one line). ``DRARL_PROGRESS=1`` draws bars anyway (a log that is
watched with ``tail -f``); ``DRARL_PROGRESS=0`` never draws one.
"""

from __future__ import annotations

import os

ENV = "DRARL_PROGRESS"


def bar_disable(progress: bool) -> bool | None:
    """tqdm's ``disable`` argument: True (no bar), False (a bar), None (a bar on a terminal only)."""
    if not progress:
        return True
    forced = os.environ.get(ENV, "").strip()
    if forced == "1":
        return False
    if forced == "0":
        return True
    return None
