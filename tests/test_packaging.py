"""What the package declares against what it imports, and the core install without the mavsdk extra.

Every third-party module imported by ``fgwp_mav``, ``fleet`` and ``sim`` must be a core dependency
or an extra; mavsdk is the ``mavsdk`` extra, and without it ``solve``, the daemon's modules and the
service's configuration still work, while the MAVSDK backend says which extra to install.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from fgwp_mav.service.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
PACKAGES = ("fgwp_mav", "fleet", "sim")
# modules that come with a declared distribution under another name
PROVIDED_BY = {"ns": "ns3", "cppyy": "ns3"}


def _dist_name(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def _imported_top_level_modules() -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for n in names:
                    top = n.split(".")[0]
                    if top not in sys.stdlib_module_names and top not in PACKAGES:
                        found.setdefault(top, set()).add(str(f.relative_to(ROOT)))
    return found


def test_every_imported_distribution_is_declared():
    core = {_dist_name(r) for r in PROJECT["dependencies"]}
    extras = {
        name: {_dist_name(r) for r in reqs}
        for name, reqs in PROJECT["optional-dependencies"].items()
    }
    declared = core.union(*extras.values())
    installed = importlib.metadata.packages_distributions()
    missing = {}
    for module, files in _imported_top_level_modules().items():
        dists = (
            {PROVIDED_BY[module]}
            if module in PROVIDED_BY
            else {d.lower().replace("_", "-") for d in installed.get(module, [module])}
        )
        if not dists & declared:
            missing[module] = sorted(files)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    assert "fastcrc" in core  # fleet/codec.py imports it directly
    assert "mavsdk" not in core and extras["mavsdk"] == {"mavsdk"}
    assert "pytest-benchmark" not in declared  # nothing uses it


def test_make_test_installs_the_mavsdk_extra():
    assert re.search(
        r"pip install .*-e '\.\[[a-z,]*\bmavsdk\b[a-z,]*\]'", (ROOT / "Makefile").read_text()
    )


# Runs in a child process where `import mavsdk` fails, as on a machine without the extra.
NO_MAVSDK = """
import sys
sys.modules["mavsdk"] = None  # `import mavsdk` and `import mavsdk.asyncio` now raise ImportError
import fgwp_mav.service.daemon, fgwp_mav.service.oneshot, fleet, sim.fleet
from fgwp_mav.cli import main
code = main(["solve", sys.argv[1], "--json"])
try:
    import fleet.mavsdk_backend
except ModuleNotFoundError as e:
    print("backend:", e.name, e, file=sys.stderr)
from fgwp_mav.service.config import ConfigError, load_config
try:
    load_config(None, {"FGWP_FLEET__FGW_BACKEND": "mavsdk"})
except ConfigError as e:
    print("config:", e, file=sys.stderr)
sys.exit(code)
"""


def test_core_works_without_mavsdk_and_the_backend_names_the_extra():
    p = subprocess.run(
        [sys.executable, "-c", NO_MAVSDK, str(ROOT / "configs/porto-city-park.json")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr
    assert '"status": "optimal"' in p.stdout or '"status":"optimal"' in p.stdout, p.stdout[:500]
    backend = [x for x in p.stderr.splitlines() if x.startswith("backend:")]
    assert (
        backend and backend[0].startswith("backend: mavsdk ") and "fgwp-mav[mavsdk]" in backend[0]
    ), p.stderr
    config = [x for x in p.stderr.splitlines() if x.startswith("config:")]
    assert config and "fleet.fgw_backend" in config[0] and "fgwp-mav[mavsdk]" in config[0], p.stderr


def test_mavsdk_backend_is_accepted_where_mavsdk_is_installed():
    pytest.importorskip(
        "mavsdk.asyncio", reason="needs the mavsdk extra: pip install 'fgwp-mav[mavsdk]'"
    )
    assert load_config(None, {"FGWP_FLEET__FGW_BACKEND": "mavsdk"}).fleet.fgw_backend == "mavsdk"
    with pytest.raises(ConfigError, match="fgw_backend"):
        load_config(None, {"FGWP_FLEET__FGW_BACKEND": "grpc"})
