"""The atomic writers: whole files, the user's umask, the folder synced after the rename."""

import json
import os
import stat

import numpy as np
import pytest
import torch

from ftadp_torch import io


@pytest.fixture(params=[0o022, 0o027, 0o002])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def test_files_get_the_mode_of_the_umask(tmp_path, umask):
    # open() would give 0666 & ~umask (0644 under 022); mkstemp alone gives 0600
    io.save_json(tmp_path / "m.json", {"a": 1})
    io.save_torch(tmp_path / "c.pt", {"w": torch.ones(2)})
    io.save_npz(tmp_path / "t.npz", x=np.arange(3))
    for name in ("m.json", "c.pt", "t.npz"):
        mode = stat.S_IMODE((tmp_path / name).stat().st_mode)
        assert mode == 0o666 & ~umask, (name, oct(mode))
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 1}
    assert torch.equal(torch.load(tmp_path / "c.pt", weights_only=True)["w"], torch.ones(2))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries


def test_the_folder_is_synced_after_the_rename(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        calls.append(("fsync", stat.S_ISDIR(os.fstat(fd).st_mode)))
        return real_fsync(fd)

    def replace(a, b):
        calls.append(("replace", None))
        return real_replace(a, b)

    monkeypatch.setattr(io.os, "fsync", fsync)
    monkeypatch.setattr(io.os, "replace", replace)
    io.save_json(tmp_path / "m.json", [1])
    # the file's data, then the rename, then the folder that holds the new name
    assert calls == [("fsync", False), ("replace", None), ("fsync", True)]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    io.save_json(tmp_path / "m.json", {"v": 1})

    def crash(f):
        f.write(b'{"v": 2')  # half a file, then the writer dies
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        io._atomic(tmp_path / "m.json", crash)
    assert json.loads((tmp_path / "m.json").read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_the_figures_leave_the_backend_and_pyplot_alone():
    # a notebook's backend stays; the figures are matplotlib Figures outside pyplot
    import subprocess
    import sys

    code = (
        "import matplotlib; matplotlib.use('pdf');"
        "import numpy as np, matplotlib.pyplot as plt;"
        "from ftadp_torch.plots import make_figures;"
        "t = np.linspace(0, 1, 5); x = np.zeros((5, 1, 2)); u = np.zeros((5, 1, 2));"
        "tr = dict(t=t, x=x, xd=np.zeros((5, 2)), u=u, err=np.zeros((5, 1)));"
        "figs = make_figures(tr, ['v', 'w'], ['m/s', 'rad/s'], eps=1.0);"
        "assert matplotlib.get_backend() == 'pdf', matplotlib.get_backend();"
        "assert plt.get_fignums() == [], plt.get_fignums();"
        "print(len(figs))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) >= 3
