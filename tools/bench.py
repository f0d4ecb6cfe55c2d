#!/usr/bin/env python
"""Engine benchmark: ``python tools/bench.py [options]`` = ``soil-dem bench [options]``.

A thin wrapper; the implementation (and the description of what is measured) lives in
:mod:`soil_dem.bench` (the command: :mod:`soil_dem.experiments.bench_command`).  ``python tools/bench.py --help`` lists the options.
"""
from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from soil_dem.experiments.bench_command import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
