import json
import os
import stat
import subprocess
import sys

import pytest

from dwamlib.utils.io import atomic_write_bytes, atomic_write_json


def test_atomic_write_replaces_whole_files_with_normal_permissions(tmp_path):
    path = tmp_path / "sub" / "a.json"
    atomic_write_json(path, {"x": 1})
    atomic_write_json(path, {"x": 2})
    assert json.loads(path.read_text()) == {"x": 2}
    assert list(path.parent.iterdir()) == [path]  # no temporary file left behind
    mode = stat.S_IMODE(path.stat().st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "b.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [path]


_FRAGMENT = """
import sys, numpy as np
if sys.argv[1] == "pin":
    from dwamlib.utils.memory import pin_mmap_threshold
    assert pin_mmap_threshold()
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 1e6
a = np.ones(1 << 20, np.uint8); del a  # raises glibc's dynamic threshold past 1 MB
before = rss()
big, small = [], []
for i in range(300):  # 1 MB arrays, each followed by a small one that stays
    big.append(np.ones(1 << 20, np.uint8)); small.append(np.ones(2048, np.uint8))
del big
print(rss() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_pinned_mmap_threshold_gives_freed_arrays_back():
    """300 MB of 1 MB arrays freed between small ones that stay: by default the heap keeps
    them resident (glibc raised its threshold past 1 MB), pinned they go back."""
    from dwamlib.utils.memory import pin_mmap_threshold

    def grown(mode):
        out = subprocess.run([sys.executable, "-c", _FRAGMENT, mode], capture_output=True)
        assert out.returncode == 0, out.stderr.decode()
        return float(out.stdout)

    assert grown("default") > 200 and grown("pin") < 50
    with pytest.raises(ValueError, match="nbytes"):
        pin_mmap_threshold(0)
