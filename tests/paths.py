"""Where the shared, read-only reference material and real data live: `../shared` beside the repository."""

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
REFERENCE_4B = SHARED / "reference" / "qwen3vl_4b_instruct"
DATA = SHARED / "data"

needs_reference_4b = pytest.mark.skipif(
    not (REFERENCE_4B / "config.json").is_file(), reason="../shared/reference/qwen3vl_4b_instruct not present"
)
