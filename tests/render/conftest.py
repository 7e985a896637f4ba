"""Make the test asset writer importable from the render tests (and the benchmark)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
