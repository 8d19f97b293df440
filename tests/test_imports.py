"""The science package stays pure: importing it loads no dask, zarr or click."""

import subprocess
import sys


def test_paintlight_imports_no_pipeline_libraries():
    code = (
        "import sys, importlib, pkgutil, paintlight\n"
        "for m in pkgutil.walk_packages(paintlight.__path__, 'paintlight.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(n for n in ('dask', 'zarr', 'click', 'distributed') if n in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"paintlight imported {out.stdout.strip()}"
