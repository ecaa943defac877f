"""Write the golden files of tests/test_golden.py: python tests/golden/regenerate.py

Run it only when a change to the generated files is intended, and say why in the commit.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.conftest import GOLDEN, GOLDEN_CONFIGS, emit_golden  # noqa: E402

if __name__ == "__main__":
    for which in GOLDEN_CONFIGS:
        print(emit_golden(GOLDEN, which))
