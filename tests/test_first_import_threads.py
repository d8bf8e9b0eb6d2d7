"""A first import from several threads at once returns the whole module (``_utils.process_state``).

``make demo`` runs model kinds side by side in threads; each one's first call may be a
module's first import. Python puts a module into ``sys.modules`` before its code has run, so a
thread that takes it from there too early gets a half-made module. Each test starts a fresh
interpreter: in this one the modules are imported already.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str, tmp_path) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=240,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def test_import_quietly_from_threads_waits_for_a_slow_first_import(tmp_path):
    # A module whose code takes a while: a thread that took it half made would miss DONE.
    (tmp_path / "slow_module.py").write_text("import time\ntime.sleep(0.5)\nDONE = True\n")
    code = """
        import contextlib, io, sys, threading
        sys.path.insert(0, ".")
        from cflow_jax._utils.process_state import import_quietly
        seen, errors = [], []
        def go():
            try:
                module = import_quietly("slow_module", lambda: contextlib.redirect_stdout(io.StringIO()))
                seen.append(module.DONE)
            except Exception as e:
                errors.append(repr(e))
        threads = [threading.Thread(target=go) for _ in range(6)]
        threads[0].start()
        import time; time.sleep(0.1)  # the first thread is inside the module's code now
        [t.start() for t in threads[1:]]
        [t.join() for t in threads]
        print(len(seen), errors)
    """
    assert _run(code, tmp_path) == "6 []"


def test_four_threads_load_lasa_and_distrax_at_once_in_a_fresh_interpreter(tmp_path):
    code = """
        import threading, jax, cflow_jax as cj
        from cflow_jax.emissions._distrax import distrax
        errors = []
        def go(shape):
            try:
                data = cj.datasets.lasa_keyframes(shape, jax.random.PRNGKey(0))
                assert len(data.success) > 0
                assert distrax().Normal is not None
            except Exception as e:
                errors.append(f"{type(e).__name__}: {e}")
        threads = [threading.Thread(target=go, args=(s,)) for s in ("Angle", "CShape", "Sine", "Worm")]
        [t.start() for t in threads]; [t.join() for t in threads]
        print(errors or "ok")
    """
    for _ in range(2):  # the race was met in 5 of 6 runs of this before the fix
        assert _run(code, tmp_path) == "ok"
