"""The science layer must stay usable without the web layer (docs/ARCHITECTURE.md)."""

import subprocess
import sys


def test_importing_models_loads_no_web_layer() -> None:
    code = (
        "import sys, models, models.cli\n"
        "import pkgutil, importlib\n"
        "for m in pkgutil.walk_packages(models.__path__, 'models.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = [n for n in ('fastapi', 'sqlalchemy', 'starlette', 'app', 'clients', 'httpx', 'websockets')"
        " if n in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"models imported web-layer modules: {out.stdout.strip()}"
