"""A wheel install (not editable) works from any folder: the wheel is built from this tree,
installed into a fresh virtual environment, and ``marse-tune`` then ``marse-mc`` run from an empty
temporary folder with their defaults (the shipped ``configs/``), writing files of mode 0644."""
import os
import shutil
import stat
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, env=None, timeout=600):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.skipif(shutil.which("g++") is None and "CXX" not in os.environ, reason="the default scenario compiles the C++ model")
def test_wheel_installs_and_runs_from_any_folder(tmp_path):
    src = tmp_path / "src"  # a copy of the tree, so that the build writes nothing into the checkout
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "results", "*.egg-info", "__pycache__", "build"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", wheels, src], cwd=tmp_path)
    (wheel,) = wheels.glob("marse_jax-*.whl")

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    site = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path).stdout.strip()
    # the dependencies (jax, mujoco, ...) from this environment; the package itself only from the wheel
    # (a path added by a .pth file is not a site folder, so this environment's editable install is inert)
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--quiet", "--no-deps", wheel], cwd=tmp_path)

    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = _run([py, "-c", "import marse_jax; print(marse_jax.__file__)"], cwd=work, env=env).stdout.strip()
    assert where.startswith(site), f"marse_jax imported from {where}, not from the wheel in {site}"

    old = os.umask(0o022)
    try:
        _run([env_dir / "bin" / "marse-tune", "--steps", "1", "--seeds", "1", "--duration", "0.05", "--no-report"],
             cwd=work, env=env)
        gains = work / "results" / "tuned" / "default.toml"
        assert gains.is_file()
        _run([env_dir / "bin" / "marse-mc", "--seeds", "2", "--chunk", "2", "--duration", "0.05", "--no-plots", "--quiet"],
             cwd=work, env=env)
    finally:
        os.umask(old)
    written = [p for p in work.rglob("*") if p.is_file()]
    assert (work / "results" / "mc" / "run" / "summary.json") in written
    for p in written:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, f"{p} has mode {oct(stat.S_IMODE(p.stat().st_mode))}"
    assert not [p for p in work.rglob(".*")], "hidden temporaries left behind"
