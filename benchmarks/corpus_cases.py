"""The corpus of fitting cases, now in the package (``fitting/corpus.py``, so that a study run from an
installed pbrfit finds them); this module re-exports it for the benchmarks and their tests."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitting.corpus import *  # noqa: E402,F401,F403
from fitting.corpus import (  # noqa: E402,F401  (the case builders the tests call by name)
    case_atlas, case_dark, case_fine_detail, case_piecewise, case_rough_high, case_rough_low, case_smooth,
    case_uniform_sky)
