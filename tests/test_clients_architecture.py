"""The clients talk to the service over the wire only (docs/ARCHITECTURE.md).

``clients`` never imports ``app`` (nor the web framework behind it), and the bedside and stream
clients, which a bedside machine installs with ``pip install .[clients]``, load none of the science
(``models``, torch, numpy, numba, matplotlib): checked in a fresh interpreter, through ``sys.modules``.
"""

from __future__ import annotations

import ast
import importlib.metadata
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

CLIENTS = Path(__file__).resolve().parents[1] / "clients"
WEB_LAYER = ("app", "fastapi", "starlette", "sqlalchemy", "alembic", "uvicorn")
SCIENCE = ("models", "torch", "numpy", "scipy", "numba", "matplotlib", "gymnasium")
# What a bedside machine runs: the two client libraries and the bedside program.
WIRE_CLIENTS = ("clients.bedside", "clients.bedside.cli", "clients.stream", "clients.stream.client")


def _loaded_after_import(modules: list[str], roots: tuple[str, ...]) -> list[str]:
    code = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        f"roots = {roots!r}\n"
        "print(json.dumps(sorted({n.split('.')[0] for n in sys.modules if n.split('.')[0] in roots})))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=CLIENTS.parent
    )
    return list(json.loads(out.stdout.strip().splitlines()[-1]))


def _all_client_modules() -> list[str]:
    names = []
    for path in sorted(CLIENTS.rglob("*.py")):
        parts = path.relative_to(CLIENTS.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_no_client_module_mentions_app_in_an_import() -> None:
    """Also the imports inside functions, which importing the module would not run."""
    offenders = []
    for path in sorted(CLIENTS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            offenders += [
                f"{path.relative_to(CLIENTS.parent)}:{node.lineno} {n}"
                for n in names
                if n.split(".")[0] in WEB_LAYER
            ]
    assert offenders == [], f"clients import the web layer: {offenders}"


def test_importing_every_client_module_loads_no_web_layer() -> None:
    modules = _all_client_modules()
    assert "clients.bedside.cli" in modules and "clients.loadtest.cli" in modules
    loaded = _loaded_after_import(modules, WEB_LAYER)
    assert loaded == [], f"importing clients loaded {loaded}"


def test_bedside_and_stream_clients_load_no_science() -> None:
    loaded = _loaded_after_import(list(WIRE_CLIENTS), SCIENCE + WEB_LAYER)
    assert loaded == [], f"the bedside/stream clients loaded {loaded}"


def test_bedside_program_help_runs_without_the_science() -> None:
    """``python -m clients.bedside --help`` with torch, numpy and models made unimportable."""
    code = (
        "import sys\n"
        f"for name in {SCIENCE!r}:\n"
        "    sys.modules[name] = None  # import of it raises ImportError\n"
        "sys.argv = ['bedside', '--help']\n"
        "import runpy\n"
        "runpy.run_module('clients.bedside', run_name='__main__')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=CLIENTS.parent, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "stream" in out.stdout and "export" in out.stdout


def _requirement_names(requirements: list[str]) -> set[str]:
    return {re.split(r"[\s\[<>=!~;@]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requirements}


def test_the_clients_extra_covers_what_the_wire_clients_import_and_brings_no_science() -> None:
    """``pip install .[clients]`` (the core and the clients extra) is enough for the bedside and stream clients."""
    project = tomllib.loads((CLIENTS.parent / "pyproject.toml").read_text())["project"]
    installed = _requirement_names(project["dependencies"] + project["optional-dependencies"]["clients"])
    assert not installed & {"torch", "numpy", "scipy", "numba", "matplotlib", "gymnasium"}, installed
    stdlib = set(sys.stdlib_module_names)
    imported: set[str] = set()
    for folder in ("bedside", "stream", "common"):
        for path in (CLIENTS / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    imported |= {alias.name.split(".")[0] for alias in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    imported.add(node.module.split(".")[0])
    third_party = imported - stdlib - {"clients", "__future__"}
    distributions = importlib.metadata.packages_distributions()
    missing = {
        module: distributions.get(module)
        for module in sorted(third_party)
        if not {d.lower().replace("_", "-") for d in distributions.get(module, [module])} & installed
    }
    assert missing == {}, f"imported by the wire clients but not in the core or the clients extra: {missing}"
