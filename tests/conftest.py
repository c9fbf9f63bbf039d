import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402


@pytest.fixture
def stack(tmp_path):
    from tests.sitl import Stack

    s = Stack(tmp=tmp_path)
    yield s
    s.stop()
