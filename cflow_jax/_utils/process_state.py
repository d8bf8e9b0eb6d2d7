"""One lock for code that swaps process-wide state for a moment.

``contextlib.redirect_stdout`` replaces ``sys.stdout`` and ``warnings.catch_warnings`` the
warning filters for the whole process, not for the calling thread. Two threads doing so at
once (units or fits run side by side, ``_utils.side_by_side``) can each restore the value the
other set, leaving stdout pointing at a buffer (every later print lost: it happened to the
monitoring experiment's table) or every warning silenced. Code that swaps them holds
``SWAP_LOCK`` for the swap's duration.
"""

from __future__ import annotations

import threading

SWAP_LOCK = threading.RLock()
