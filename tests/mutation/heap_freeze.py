"""pytest plugin of ``make mutation``: freeze the heap that mutmut's forked mutant runs inherit.

mutmut runs the stats and clean runs in its main process, then forks one child per mutant, and
each child's pytest session ends in full garbage collections (``gc_collect_harder``). With
CasADi, SciPy and the test modules loaded that is about 90,000 objects and 0.1-0.3 s a mutant,
often more than the mutant's tests. Freezing the inherited objects (``gc.freeze``) keeps them
out of the children's collections; nothing inherited is garbage the tests depend on collecting.
"""

from __future__ import annotations

import gc

import pytest


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    """After each session of the main process, move what survives it to the permanent generation."""
    del config
    gc.collect()
    gc.freeze()
