"""Where the suite and the checkout are, for tests that start Python processes or read the
project's own files: the same from every sub-folder of tests/."""
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parent  # the shared helpers (physics_helpers, campaign_helpers)
REPO_ROOT = TESTS_DIR.parent
