"""The package on its own: a wheel built from the sources, installed into a fresh virtual
environment, runs from a folder with no checkout in reach (its configs are inside it,
``pkg://ftadp_torch.conf``); the run-time imports are declared dependencies."""

from __future__ import annotations

import ast
import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "ftadp_torch"
IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "build", "dist", "runs", "*.egg-info", "__pycache__", ".*_cache"
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=IGNORE)
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    out = subprocess.run([*cmd, "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    (whl,) = (tmp / "dist").glob("ftadp_torch-*.whl")
    return whl


def test_the_wheel_holds_every_config(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    confs = {
        f"ftadp_torch/conf/{p.relative_to(ROOT / 'conf')}" for p in (ROOT / "conf").rglob("*.yaml")
    }
    assert confs and confs <= names, sorted(confs - names)
    # every module, also of a subpackage (the packages are listed in pyproject.toml)
    mods = {f"ftadp_torch/{p.relative_to(PACKAGE).as_posix()}" for p in PACKAGE.rglob("*.py")}
    assert "ftadp_torch/bases/rbf.py" in mods and mods <= names, sorted(mods - names)
    meta = (
        zipfile.ZipFile(wheel)
        .read(next(n for n in names if n.endswith(".dist-info/METADATA")))
        .decode()
    )
    entry = (
        zipfile.ZipFile(wheel)
        .read(next(n for n in names if n.endswith(".dist-info/entry_points.txt")))
        .decode()
    )
    assert "ftadp-train = ftadp_torch.cli:main" in entry
    assert "Requires-Dist: scipy" in meta and "Requires-Dist: pyyaml" in meta


@pytest.mark.slow
def test_the_wheel_installed_in_a_fresh_venv_runs_from_another_folder(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps"]
    out = subprocess.run([*pip, str(wheel)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    # the dependencies (not the package) from this environment: a path entry, so this
    # environment's own install of ftadp_torch (an editable finder) is not activated
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    Path(site, "deps_of_the_test.pth").write_text("\n".join(sorted(deps)) + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run(
        [str(py), "-c", "import ftadp_torch.conf as c; print(c.__file__)"],
        cwd=work, capture_output=True, text=True, env=env, check=True,
    ).stdout.strip()  # fmt: skip
    assert where.startswith(str(venv)), where  # the installed copy, not the checkout
    short = ["trainer.t_final=0.2", "trainer.value_check.samples=0", "trainer.progress=false"]
    for name, extra in (("default", []), ("lqr", ["controller=lqr", "experiment=paper"])):
        run = subprocess.run(
            [str(venv / "bin" / "ftadp-train"), *short, *extra, f"hydra.run.dir=out/{name}"],
            cwd=work, capture_output=True, text=True, env=env,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr[-2000:]
        metrics = json.loads((work / "out" / name / "metrics.json").read_text())
        assert metrics["status"] == "ok", metrics
    assert metrics["controller"] == "LQRController"


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


# the optional parts: each import behind its extra (a missing one is a one-line message)
OPTIONAL = {"casadi": "opt", "gymnasium": "rl", "hydra_plugins": "sweeps"}
# imported only to ask whether it is there (toolchain.py: torch.compile's GPU backend,
# shipped with torch's CUDA builds)
PROBED = {"triton"}


def test_every_run_time_import_is_a_declared_dependency():
    """Each third-party module the package imports (anywhere in its code) comes from a
    distribution in ``dependencies``, or from one of an extra that guards it."""
    dist = md.distribution("ftadp_torch")
    required, extras = set(), {}
    for req in dist.requires or []:
        name = req.split(";")[0].split("[")[0].split("<")[0].split(">")[0].split("=")[0]
        name = name.strip().lower().replace("_", "-")
        if "extra ==" in req:
            extra = req.split("extra ==")[1].strip().strip("'\"")
            extras.setdefault(extra, set()).add(name)
        else:
            required.add(name)
    top = md.packages_distributions()
    stdlib = set(sys.stdlib_module_names)
    for path in PACKAGE.rglob("*.py"):
        for mod in _imports(path) - stdlib - PROBED - {"ftadp_torch"}:
            dists = {d.lower().replace("_", "-") for d in top.get(mod, [])}
            assert dists, f"{path.name} imports {mod}, which no installed distribution provides"
            if dists & required:
                continue
            extra = OPTIONAL.get(mod)
            assert extra is not None, f"{path.name} imports {mod} ({dists}): not a dependency"
            assert dists & extras.get(extra, set()), f"{mod} is not in the extra [{extra}]"
