"""The MediaPipe tests (`make test-pose`, .venv-pose): the same environment as tests/core."""
import os

os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("SOURCE_DATE_EPOCH", "1700000000")
