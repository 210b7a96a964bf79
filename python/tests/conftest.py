import sys
from pathlib import Path

# The helpers module sits beside the tests.
sys.path.insert(0, str(Path(__file__).parent))
