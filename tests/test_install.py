"""The package as a user installs it: the wheel, built from the checkout, installed into a fresh
virtual environment outside the repository, finds its scenario files and starts its commands.

The fresh environment takes the third-party libraries from this test environment's
site-packages (a ``.pth`` line, so no index is needed and the checkout's editable install is not
seen: a path in a ``.pth`` file is not scanned for ``.pth`` files itself); flowswarm itself
comes only from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

PROBE = """
import json
import companion, sim_bridge, flowswarm_lab
from companion.scenario import load_scenario
from companion.config import CONFIG_DIR
sc = load_scenario("paper_delta_obstacles")
print(json.dumps({"companion": companion.__file__, "sim": sim_bridge.__file__,
                  "configs": str(CONFIG_DIR), "vehicles": sc.n_vehicles,
                  "mass": sc.vehicle.mass_kg}))
"""


def run(args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=600, check=True, **kw)


def test_the_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    # given the wheel built from a copy of the checkout (the build writes beside its sources)
    src = tmp_path / "src"
    junk = (".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(REPO, src, symlinks=True, ignore=shutil.ignore_patterns(*junk))
    wheels = tmp_path / "wheels"
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(src)])
    [wheel] = wheels.glob("flowswarm-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "companion/configs/paper_delta_obstacles.yaml" in names
    assert "companion/configs/vehicles/quad_table2.yaml" in names
    assert not any(n.startswith("tests/") for n in names)
    # when it is installed into a fresh virtual environment outside the repository
    venv = tmp_path / "venv"
    run([sys._base_executable, "-m", "venv", str(venv)])
    py = venv / "bin" / "python"
    site = run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
    (Path(site.stdout.strip()) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)])
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # then it loads a scenario by name from the files it shipped with, not from the checkout
    got = json.loads(run([str(py), "-c", PROBE], cwd=tmp_path, env=env).stdout)
    for key in ("companion", "sim", "configs"):
        assert Path(got[key]).is_relative_to(venv), got
    assert got["vehicles"] == 8 and got["mass"] == 1.023
    # and its commands start
    for script in ("flowswarm-companion", "flowswarm-sim", "flowswarm"):
        out = run([str(venv / "bin" / script), "--help"], cwd=tmp_path, env=env)
        assert "usage:" in out.stdout


def test_the_readmes_table_of_companion_options_is_the_program():
    """Every option of ``flowswarm-companion`` is in the README's table, and every option the
    table names exists."""
    import re

    from companion.cli import build_parser

    text = (REPO / "README.md").read_text()
    start = text.index("The companion's options (`flowswarm-companion --help`")
    table = text[start : text.index("\n\n", text.index("| option | what |", start))]
    named = set(re.findall(r"`(-{1,2}[a-z0-9-]+)", table))
    actual = {
        o for a in build_parser()._actions for o in a.option_strings if o not in ("-h", "--help")
    }
    assert named == actual, (sorted(actual - named), sorted(named - actual))
