"""The three parts and their one-way dependencies, read from the import graph, so they hold later
too:

- the vehicle runtime (``companion``) imports neither the simulator nor the laboratory;
- its guidance core (``companion.guidance``) is pure: nothing of the runtime's I/O (MAVLink,
  Zenoh, sockets, processes, files of records), only numpy / scipy / numba and itself;
- the simulator (``sim_bridge``) may import the runtime's guidance core, wire format, frames,
  MAVLink numbers and configuration, never the laboratory;
- the laboratory (``flowswarm_lab``) may import both.

Every ``import`` counts, also those inside functions (a lazy import is still a dependency). And a
started companion process, flying against the scripted autopilot, has loaded none of the
laboratory's libraries.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PARTS = ("companion", "sim_bridge", "flowswarm_lab")
#: What the guidance core may import besides itself and the standard library's pure modules.
GUIDANCE_MAY = {"numpy", "scipy", "numba"}
#: Standard-library modules that do I/O or concurrency: none of them in the guidance core.
IO_MODULES = {"socket", "select", "subprocess", "threading", "asyncio", "os", "io", "pathlib"}
#: The laboratory's libraries (and the tests'): never imported by the runtime, never loaded by a
#: companion. (The rival avoidance laws that need OSQP and RVO2-3D are flowswarm_lab.rivals;
#: filterpy is the tests' reference for the tracker's Kalman filter.)
LAB_LIBRARIES = {"matplotlib", "osqp", "rvo23d", "mavsdk", "pytest", "hypothesis", "filterpy"}


def modules() -> dict[str, Path]:
    out = {}
    for part in PARTS:
        for path in sorted((REPO / part).rglob("*.py")):
            rel = path.relative_to(REPO).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            out[name] = path
    return out


def imports(path: Path, module: str) -> list[tuple[str, bool]]:
    """(imported module, at module level) for every import statement in the file."""
    tree = ast.parse(path.read_text(), str(path))
    top = {id(node) for node in tree.body}
    for node in tree.body:  # `if TYPE_CHECKING:` / `try:` blocks at the top count as top level
        if isinstance(node, ast.If | ast.Try):
            top |= {id(n) for n in ast.walk(node)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the package
                base = module.split(".")[: -node.level]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((name, id(node) in top))
    return found


GRAPH = {m: imports(p, m) for m, p in modules().items()}


def root(name: str) -> str:
    return name.split(".")[0]


def test_the_graph_was_read():
    assert {"companion.app", "companion.guidance.law", "sim_bridge.server"} <= set(GRAPH)
    assert {"flowswarm_lab.launcher", "flowswarm_lab.campaign", "flowswarm_lab.metrics"} <= set(
        GRAPH
    )
    assert ("companion.guidance.flow", True) in GRAPH["companion.guidance.law"]


@pytest.mark.parametrize(
    ("part", "forbidden"),
    [("companion", {"sim_bridge", "flowswarm_lab"}), ("sim_bridge", {"flowswarm_lab"})],
)
def test_dependencies_run_one_way(part, forbidden):
    bad = [
        (m, name)
        for m, found in GRAPH.items()
        if root(m) == part
        for name, _ in found
        if root(name) in forbidden
    ]
    assert bad == []


def test_the_guidance_core_is_pure():
    bad = []
    for m, found in GRAPH.items():
        if not m.startswith("companion.guidance"):
            continue
        for name, _ in found:
            r = root(name)
            if r == "companion" and not name.startswith("companion.guidance"):
                bad.append((m, name))  # the runtime around it: transport, records, config
            elif r in IO_MODULES or r in {"zenoh", "pymavlink", "yaml"}:
                bad.append((m, name))
            elif r in LAB_LIBRARIES:
                bad.append((m, name))
            elif r not in GUIDANCE_MAY | {"companion", "__future__"} | sys.stdlib_module_names:
                bad.append((m, name))  # a third-party library nobody approved
    assert bad == []


def test_the_runtime_imports_no_laboratory_library():
    bad = [
        (m, name)
        for m, found in GRAPH.items()
        if root(m) in ("companion", "sim_bridge")
        for name, _ in found
        if root(name) in LAB_LIBRARIES
    ]
    assert bad == []


STARTED_COMPANION = """
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from scripted_autopilot import ScriptedAutopilot
from companion.app import Companion, CompanionConfig
from companion.scenario import load_scenario
ap = ScriptedAutopilot("px4", system_id=1)
comp = Companion(CompanionConfig(
    scenario=load_scenario("paper_delta_obstacles"), vehicle_id=0, fc=ap.connection,
    epoch_s=ScriptedAutopilot.UNIX_AT_BOOT_S + 5.0, bus=None, out_dir=Path(tempfile.mkdtemp()),
    clock=ap.clock))
assert ap.handshake(comp.link)
comp.prepare()
assert ap.pump(comp.link, 10.0, until=lambda: comp.clock.synced)
for _ in range(round(14.0 / comp.tick_s)):  # take-off and form-up under guidance
    ap.step(comp.tick_s)
    comp.tick()
print(json.dumps({"guiding": comp.authority.guiding, "setpoints": len(ap.setpoints),
                  "modules": sorted(sys.modules)}))
comp.close()
ap.close()
"""


def test_a_started_companion_loads_no_laboratory_library(tmp_path):
    env = dict(os.environ, MAVLINK20="1")
    out = subprocess.run(
        [sys.executable, "-c", STARTED_COMPANION, str(REPO / "tests")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["guiding"] and got["setpoints"] > 50  # it flew under guidance
    loaded = {root(m) for m in got["modules"]}
    assert loaded & (LAB_LIBRARIES | {"sim_bridge", "flowswarm_lab"}) == set()
