"""The installed layout: the Warp kernels live in the top-level kernels/ folder and install as
``picawarp.kernels`` (pyproject.toml's package-dir), in an editable install and in a wheel."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import picawarp
import picawarp.kernels

ROOT = Path(__file__).resolve().parents[1]


def test_kernels_import_from_the_top_level_folder():
    package = Path(picawarp.__file__).resolve().parent
    kernels = Path(picawarp.kernels.__file__).resolve().parent
    if package == ROOT / "picawarp":  # this source tree: the editable install, or `python -m` at the root
        assert kernels == ROOT / "kernels"  # a stale picawarp/kernels/ folder would shadow it
    else:  # an installed wheel
        assert kernels == package / "kernels"


def test_wheel_holds_every_module_and_imports_from_another_folder(tmp_path):
    source = tmp_path / "source"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in ("picawarp", "kernels"):
        shutil.copytree(ROOT / folder, source / folder, ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", str(source), "-w", str(tmp_path / "wheel")], check=True)
    (wheel,) = (tmp_path / "wheel").glob("picawarp-*.whl")

    expected = {p.relative_to(ROOT).as_posix() for p in (ROOT / "picawarp").rglob("*.py")
                if "__pycache__" not in p.parts}
    expected |= {f"picawarp/kernels/{p.name}" for p in (ROOT / "kernels").glob("*.py")}
    with zipfile.ZipFile(wheel) as archive:
        modules = {name for name in archive.namelist() if name.endswith(".py")}
        archive.extractall(tmp_path / "site")
    assert modules == expected
    assert "picawarp/kernels/rays.py" in modules

    # run from a folder without the source tree: the wheel's files alone
    code = ("import picawarp.kernels, picawarp.warp_ops.ops; "
            "print(picawarp.kernels.__file__); print(picawarp.warp_ops.ops.__file__)")
    shown = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True, capture_output=True,
                           text=True, env={**os.environ, "PYTHONPATH": str(tmp_path / "site")}).stdout
    site = (tmp_path / "site").resolve()
    assert [Path(line).resolve() for line in shown.split()] == [
        site / "picawarp" / "kernels" / "__init__.py", site / "picawarp" / "warp_ops" / "ops.py"]


def test_ci_runs_the_readmes_set_up_and_test_commands():
    """.ci/run installs and tests with README's own lines (CI checks what a reader types), with
    the tests' random inputs pinned by PICAWARP_TEST_SEED (tests/conftest.py)."""
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    readme = (ROOT / "README.md").read_text().splitlines()
    for marker in ('pip install -e ".[test]"', "python -m pytest -n 2 tests"):
        (line,) = [line for line in readme if line.startswith(("pip ", "python ")) and marker in line]
        assert line in ci, line
    assert any(line.startswith("export PICAWARP_TEST_SEED=") for line in ci)
