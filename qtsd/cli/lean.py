"""Modules that scipy loads and no qtsd command uses are loaded only when something reads them (issue 21).

scipy.linalg (1.17) clones numpy's namespace into its bundled array_api_compat with `from numpy import *`,
and numpy's ``__all__`` names its lazily loaded submodules, so every process that imports scipy.linalg
also ran numpy.testing (with importlib.metadata and email), numpy.f2py (its Fortran parser, with
charset_normalizer), numpy.polynomial and a few more, and scipy's docstring parser loads pydoc: 6 MB of
the daemon's 80 MB and about 0.25 s of every command's start (`python -X importtime`, the ADAM driver
against `qtsd plant --pty`, 2026-12-21). These are bound as modules that importlib loads on their first
attribute read (importlib.util.LazyLoader, the standard library's lazy import), so code that uses them
gets the real module, and the daemon never pays for them.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys

# Each is loaded only by that clone (numpy's) or by scipy._lib._docscrape (pydoc), and is imported once:
# a second `import` statement reads the module's __spec__, which loads it (numpy.ma, numpy.random and
# numpy.fft are imported again by scipy, so deferring them gains nothing and they are not here).
DEFERRED = frozenset({"numpy.testing", "numpy.f2py", "numpy.polynomial", "numpy.ctypeslib", "numpy.rec",
                      "numpy.char", "numpy.strings", "pydoc"})


class _DeferredFinder:
    """A finder before the others: the real spec of a DEFERRED module, with its loader made lazy."""

    def find_spec(self, name, path, target=None):
        if name not in DEFERRED:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return None
        spec.loader = importlib.util.LazyLoader(spec.loader)
        return spec


def defer_unused_modules() -> None:
    """Install the finder once, before numpy or scipy is first imported; a module loaded already stays."""
    if not any(isinstance(f, _DeferredFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _DeferredFinder())
