"""Progress bars for long work (first-use caches, assessor training, recording, data preparation).

:func:`progress_bar` is a :class:`tqdm.tqdm` on stderr with the project's settings: it shows the
count, the rate and the time left, refreshes at most once a second (log files stay small), and
is switched off with ``TQDM_DISABLE=1`` (tqdm's own setting).
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(total: int | None, desc: str, unit: str = "it", leave: bool = True) -> tqdm:
    """A progress bar of ``total`` steps labelled ``desc`` (use it as a context manager and
    ``update(n)`` it, or set ``n`` and ``refresh()``)."""
    return tqdm(total=total, desc=desc, unit=unit, leave=leave, file=sys.stderr, mininterval=1.0,
                dynamic_ncols=True, smoothing=0.1)


__all__ = ["progress_bar"]
