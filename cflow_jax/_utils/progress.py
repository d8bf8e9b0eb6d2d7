"""Progress bars: fed from inside jitted loops through jax.debug.callback, or over host loops (``steps``)."""

from __future__ import annotations

import contextlib

import jax

_bars: list = []


def _update(i, value):
    if _bars:
        bar = _bars[-1]
        bar.update(1)
        bar.set_postfix(loglik=f"{float(value):.3f}")


def progress_callback(i, value) -> None:
    """Call inside jit: advances the innermost open progress bar by one."""
    jax.debug.callback(_update, i, value, ordered=True)


@contextlib.contextmanager
def progress_bar(total: int, enabled: bool = True, desc: str = ""):
    """Opens a tqdm bar that progress_callback advances; a no-op when not enabled."""
    if not enabled:
        yield None
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc=desc, leave=False)
    _bars.append(bar)
    try:
        yield bar
    finally:
        _bars.remove(bar)
        bar.close()


@contextlib.contextmanager
def steps(total: int, enabled: bool = True, desc: str = ""):
    """A tqdm bar over ``total`` host-side steps (``bar.update(1)``, ``bar.set_postfix_str``), or
    None when not enabled; it stays on screen when done, so the steps remain readable."""
    if not enabled:
        yield None
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc=desc, leave=True)
    try:
        yield bar
    finally:
        bar.close()
