"""`pip install .` ships every subpackage and data file the commands need (pyproject lists them explicitly)."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setuptools():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_is_listed():
    listed = set(_setuptools()["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "jaxdrive").rglob("__init__.py")}
    found |= {"jaxdrive.kernels"} if (ROOT / "kernels" / "__init__.py").exists() else set()
    assert found - listed == set(), f"subpackages missing from pyproject [tool.setuptools] packages: {found - listed}"


def test_package_data_covers_presets():
    data = _setuptools()["package-data"]["jaxdrive.scenarios"]
    presets = list((ROOT / "jaxdrive" / "scenarios" / "presets").glob("*.json"))
    assert presets
    assert all(any(Path(p.name).match(pat.split("/")[-1]) and pat.startswith("presets/") for pat in data)
               for p in presets)
