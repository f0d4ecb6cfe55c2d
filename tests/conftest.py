"""pytest set-up for the suite; the Taichi environment (no banner, no version check) is set by
soil_dem itself when it is imported (soil_dem/__init__.py).

numpy chooses its SIMD kernels by the CPU (AVX2 or AVX-512 on x86), and they round some
results differently in the last bits; a synthetic calibration campaign (a Gaussian-process
search over noisy responses) turns that into another path through the box, so the tests that
follow a campaign's path (tests/calibration/test_pipeline.py: which round steps along which
line) read differently on an AVX-512 machine than on an AVX2 one.  The suite caps numpy at
the AVX2 level (``NPY_DISABLE_CPU_FEATURES``, set before numpy is first imported, inherited by
worker processes; a setting of the caller's own wins), so that the same paths are taken on
both.  The engine's trajectories still depend on the CPU (Taichi compiles for the host
CPU), which is why no test asserts a chaotic heap's exact angle."""
import os
import sys

os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")
assert "numpy" not in sys.modules, "numpy was imported before tests/conftest.py could cap its CPU features"
