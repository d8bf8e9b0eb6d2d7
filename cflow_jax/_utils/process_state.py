"""One lock for code that swaps process-wide state for a moment.

``contextlib.redirect_stdout`` replaces ``sys.stdout`` and ``warnings.catch_warnings`` the
warning filters for the whole process, not for the calling thread. Two threads doing so at
once (units or fits run side by side, ``_utils.side_by_side``) can each restore the value the
other set, leaving stdout pointing at a buffer (every later print lost: it happened to the
monitoring experiment's table) or every warning silenced. Code that swaps them holds
``SWAP_LOCK`` for the swap's duration (``import_quietly`` does so for a module's first import).
"""

from __future__ import annotations

import importlib
import sys
import threading
from typing import Callable, ContextManager

SWAP_LOCK = threading.RLock()


def import_quietly(name: str, quiet: Callable[[], ContextManager]):
    """The module ``name``, imported on first use inside ``quiet()`` (e.g. a redirect of stdout
    or a warning filter) under ``SWAP_LOCK``; later calls return it without swapping anything."""
    module = sys.modules.get(name)
    if module is None:
        with SWAP_LOCK, quiet():
            module = importlib.import_module(name)
    return module
