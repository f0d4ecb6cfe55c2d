"""The package installs under names this project owns: soil_dem, with the experiments/ folder as
soil_dem.experiments, and nothing named ``experiments`` at top level."""
import subprocess
import sys
import tomllib
import venv
import zipfile

import pytest
from locations import REPO_ROOT

ROOT = REPO_ROOT


def _on_disk() -> set[str]:
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "soil_dem").rglob("__init__.py")}
    found |= {"soil_dem." + ".".join(p.parent.relative_to(ROOT).parts)
              for p in (ROOT / "experiments").rglob("__init__.py")}
    return {name for name in found if "__pycache__" not in name}


def test_every_package_folder_is_installed():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(config["packages"]) == _on_disk(), "pyproject's [tool.setuptools] packages must list every package"
    assert config["package-dir"] == {"soil_dem.experiments": "experiments"}
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["soil-dem"] == "soil_dem.experiments.cli:main"


@pytest.mark.slow
def test_a_wheel_installs_a_working_command_and_no_top_level_experiments(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                    "-w", str(tmp_path / "dist"), str(ROOT)], check=True, capture_output=True, timeout=600)
    wheel = next((tmp_path / "dist").glob("soil_dem-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "soil_dem/experiments/cli.py" in names and "soil_dem/data/bench_heap_5000.csv" in names
    assert not [n for n in names if n.startswith("experiments/")]
    # a fresh venv (the dependencies seen from this interpreter's site-packages), the wheel in it
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True,
                   capture_output=True, timeout=600)
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = ("import importlib.util, sys, soil_dem.experiments.cli as c\n"
             "assert c.__file__.startswith(sys.prefix), c.__file__\n"
             "assert importlib.util.find_spec('experiments') is None, 'a top-level experiments package is importable'\n"
             "assert c.main(['lab', '--help']) == 0\n"
             "assert not [m for m in sys.modules if m == 'experiments' or m.startswith('experiments.')]\n")
    done = subprocess.run([str(python), "-c", probe], cwd=work, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    help_text = subprocess.run([str(env_dir / "bin" / "soil-dem"), "--help"], cwd=work, capture_output=True,
                               text=True, timeout=300)
    assert help_text.returncode == 0 and "calibrate" in help_text.stdout, help_text.stderr
