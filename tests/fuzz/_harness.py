"""What the three fuzz targets share: the work folder and the libFuzzer entry point."""
from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)
import seeds  # noqa: E402  (puts the repository root on sys.path)

ROOT = seeds.ROOT


def work_dir(name: str) -> str:
    """A private folder for the input file (tmpfs when there is one), named by the pid.
    libFuzzer ends the process with _exit, so atexit may not run: folders of earlier
    runs whose process is gone are removed here."""
    base = os.environ.get("ANGIE_FUZZ_WORK") or ("/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir())
    prefix = f"angie-fuzz-{name}-"
    for old in os.listdir(base):
        pid = old[len(prefix):]
        if old.startswith(prefix) and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(os.path.join(base, old), ignore_errors=True)
    d = os.path.join(base, f"{prefix}{os.getpid()}")
    os.makedirs(d, exist_ok=True)
    atexit.register(shutil.rmtree, d, True)
    return d


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def write_input(folder: str, suffix: str, body: bytes) -> str:
    path = os.path.join(folder, "input" + suffix)
    with open(path, "wb") as f:
        f.write(body)
    return path


def run(test_one_input, warm_up_target: str) -> None:
    """Warm up on the seeds (lazy imports, numba) so the per-input timeout measures the
    input, then hand over to libFuzzer (argv: corpus folders and -flags)."""
    import atheris
    warnings.simplefilter("ignore")
    for data in seeds.SEEDS[warm_up_target]().values():
        test_one_input(data)
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
