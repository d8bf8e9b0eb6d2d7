"""One lock for code that swaps process-wide state for a moment, and first imports from threads.

``contextlib.redirect_stdout`` replaces ``sys.stdout`` and ``warnings.catch_warnings`` the
warning filters for the whole process, not for the calling thread. Two threads doing so at
once (units or fits run side by side, ``_utils.side_by_side``) can each restore the value the
other set, leaving stdout pointing at a buffer (every later print lost: it happened to the
monitoring experiment's table) or every warning silenced. Code that swaps them holds
``SWAP_LOCK`` for the swap's duration (``import_quietly`` does so for a module's first import).

Python puts a module into ``sys.modules`` before its code has run, so "is it in sys.modules?"
does not mean "is it imported": a second thread that takes the module from there while the
first is still running its code gets a half-made module (``AttributeError: partially
initialized module``). ``import_quietly`` returns a module from ``sys.modules`` only once its
import has finished; otherwise it goes through ``importlib``, which waits for the other
thread's import.
"""

from __future__ import annotations

import importlib
import sys
import threading
from typing import Callable, ContextManager

SWAP_LOCK = threading.RLock()


def _imported(name: str):
    """The module ``name`` if its import has finished, else None (absent or still running)."""
    module = sys.modules.get(name)
    spec = getattr(module, "__spec__", None)
    if module is None or getattr(spec, "_initializing", False):
        return None
    return module


def import_quietly(name: str, quiet: Callable[[], ContextManager]):
    """The module ``name``, imported on first use inside ``quiet()`` (e.g. a redirect of stdout
    or a warning filter) under ``SWAP_LOCK``; later calls return it without swapping anything.
    Safe from several threads at once: each gets the whole module."""
    module = _imported(name)
    if module is None:
        with SWAP_LOCK:
            module = _imported(name)  # another thread may have finished it while this one waited
            if module is None:
                with quiet():
                    module = importlib.import_module(name)
    return module
