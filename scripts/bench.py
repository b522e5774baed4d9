"""The benchmark suites' one entry point: ``python scripts/bench.py [--suite NAMES] [--quick] [--device D] ...``.

The suites live in ``scripts/benchmarks`` beside the library (as kornia keeps its benchmarks beside ``kornia/``);
``torchhand bench`` runs this same entry point from a source checkout. ``--help`` lists the suites.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchmarks.runner import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
